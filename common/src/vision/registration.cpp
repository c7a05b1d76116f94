// Registration front end: method names, homography decomposition, the reusable engine and the
// consensus of phase correlation and keypoints.
#include "semservo/vision/registration.hpp"

#include <chrono>
#include <cmath>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include <opencv2/imgproc.hpp>

#include "registration_engines.hpp"
#include "registration_internal.hpp"

namespace semservo::vision {
namespace {
struct NamedMethod {
  RegistrationMethod method;
  const char* name;
};
constexpr NamedMethod kMethods[] = {
    {RegistrationMethod::Phase, "phase"},
    {RegistrationMethod::LogPolar, "logpolar"},
    {RegistrationMethod::Orb, "orb"},
    {RegistrationMethod::Akaze, "akaze"},
    {RegistrationMethod::Sift, "sift"},
    {RegistrationMethod::FastBrief, "fast-brief"},
    {RegistrationMethod::Consensus, "consensus"},
};
bool is_keypoint(RegistrationMethod m) {
  return m == RegistrationMethod::Orb || m == RegistrationMethod::Akaze ||
         m == RegistrationMethod::Sift || m == RegistrationMethod::FastBrief;
}
}  // namespace

RegistrationMethod parse_registration_method(std::string_view name) {
  for (const auto& m : kMethods)
    if (name == m.name) return m.method;
  std::string all;
  for (const auto& m : kMethods) all += std::string(all.empty() ? "" : ", ") + m.name;
  throw std::invalid_argument("unknown registration method '" + std::string(name) + "' (one of " +
                              all + ")");
}

std::string_view registration_method_name(RegistrationMethod method) {
  for (const auto& m : kMethods)
    if (m.method == method) return m.name;
  return "unknown";
}

std::vector<std::string> registration_method_names() {
  std::vector<std::string> v;
  for (const auto& m : kMethods) v.emplace_back(m.name);
  return v;
}

void decompose_homography(Registration& r, cv::Point2d c) {
  const cv::Matx33d& H = r.H;
  const double w = H(2, 0) * c.x + H(2, 1) * c.y + H(2, 2);
  const double xc = (H(0, 0) * c.x + H(0, 1) * c.y + H(0, 2)) / w;
  const double yc = (H(1, 0) * c.x + H(1, 1) * c.y + H(1, 2)) / w;
  r.dx_px = xc - c.x;
  r.dy_px = yc - c.y;
  // H ~ [[s cos t, s sin t], [-s sin t, s cos t]] for a counter-clockwise (on screen) rotation t.
  r.rotation_deg = std::atan2(H(0, 1) - H(1, 0), H(0, 0) + H(1, 1)) * 180.0 / M_PI;
  const double det = H(0, 0) * H(1, 1) - H(0, 1) * H(1, 0);
  r.scale = det > 0 ? std::sqrt(det) : 0.0;
}

namespace {
/// The angle modulo 180 deg, in (-90, 90]: the magnitude spectrum cannot tell theta from theta +
/// 180.
double fold_half_turn(double deg) {
  while (deg > 90) deg -= 180;
  while (deg <= -90) deg += 180;
  return deg;
}

std::string rotation_text(double rotation_deg, double scale) {
  return "rotation " + detail::fmt(rotation_deg, 3) + " deg, scale " + detail::fmt(scale, 5);
}
}  // namespace

/// Rotation and scale of a pair from the translations of its four quadrants: phase correlation
/// of each quadrant gives the motion d_i of its centre, at offset o_i from the region's centre,
/// and d_i = t + [[a, b], [-b, a]] o_i with a = scale - 1, b = rotation (rad) is solved by least
/// squares. Sub-pixel block shifts over a lever arm of a third of the diagonal make this much
/// finer than the log-polar spectrum at no more cost than one full-size correlation.
class QuadrantGuard {
 public:
  explicit QuadrantGuard(const PhaseCorrelationOptions& o) {
    for (int i = 0; i < 4; ++i) blocks_.emplace_back(o);
  }
  static bool fits(cv::Rect roi) { return roi.width >= 64 && roi.height >= 64; }
  void set_reference(const cv::Mat& reference, cv::Rect roi) {
    const int w = roi.width / 2, h = roi.height / 2;
    const cv::Point2d c(roi.x + (roi.width - 1) / 2.0, roi.y + (roi.height - 1) / 2.0);
    rects_ = {cv::Rect(roi.x, roi.y, w, h), cv::Rect(roi.x + roi.width - w, roi.y, w, h),
              cv::Rect(roi.x, roi.y + roi.height - h, w, h),
              cv::Rect(roi.x + roi.width - w, roi.y + roi.height - h, w, h)};
    for (int i = 0; i < 4; ++i) {
      offsets_[i] = cv::Point2d(rects_[i].x + (w - 1) / 2.0, rects_[i].y + (h - 1) / 2.0) - c;
      blocks_[i].set_reference(reference, rects_[i]);
    }
  }
  /// Empty when a quadrant finds no significant peak (noise, or too much rotation for a block).
  std::optional<detail::RotationScale> estimate(const cv::Mat& current) {
    cv::Point2d d[4], t(0, 0);
    for (int i = 0; i < 4; ++i) {
      const Registration r = blocks_[i].estimate(current);
      if (!r.ok) return std::nullopt;
      d[i] = {r.dx_px, r.dy_px};
      t += d[i] / 4.0;
    }
    double sa = 0, sb = 0, so = 0;
    for (int i = 0; i < 4; ++i) {
      const cv::Point2d e = d[i] - t, o = offsets_[i];
      sa += e.x * o.x + e.y * o.y;
      sb += e.x * o.y - e.y * o.x;
      so += o.x * o.x + o.y * o.y;
    }
    detail::RotationScale rs;
    rs.ok = true;
    rs.scale = 1 + sa / so;
    rs.rotation_deg = sb / so * 180.0 / M_PI;
    return rs;
  }

 private:
  std::vector<PhaseCorrelator> blocks_;
  std::vector<cv::Rect> rects_;
  cv::Point2d offsets_[4];
};

struct Registrar::Impl {
  explicit Impl(const RegistrationOptions& o) : phase(o.phase) {}
  PhaseCorrelator phase;
  std::optional<detail::KeypointEngine> keypoints;
  // Rotation/scale check before phase correlation: the quadrants first, the log-polar spectrum
  // when a quadrant cannot tell (large rotations defeat the blocks too).
  std::optional<QuadrantGuard> quadrants;
  bool guard = false;
  // Log-polar registration (the method, or the guard's hand-off) with the reference cached; its
  // spectrum is the guard's second opinion.
  std::optional<detail::LogPolarEngine> log_polar;
  cv::Size size;
  cv::Rect roi;
  bool have_ref = false;
};

Registrar::Registrar(RegistrationOptions options)
    : options_(std::move(options)), impl_(std::make_unique<Impl>(options_)) {
  const RegistrationMethod m = options_.method;
  if (is_keypoint(m)) {
    impl_->keypoints.emplace(m, options_.keypoints, options_.phase);
  } else if (m == RegistrationMethod::Consensus) {
    impl_->keypoints.emplace(RegistrationMethod::Orb, options_.keypoints, options_.phase);
  }
  if (options_.rotation_guard.enabled &&
      (m == RegistrationMethod::Phase || m == RegistrationMethod::Consensus)) {
    impl_->quadrants.emplace(options_.phase);
    impl_->guard = true;
  }
  if (m == RegistrationMethod::LogPolar || m == RegistrationMethod::Phase ||
      m == RegistrationMethod::Consensus)
    impl_->log_polar.emplace(options_.log_polar, options_.phase);
}
Registrar::~Registrar() = default;
Registrar::Registrar(Registrar&&) noexcept = default;
Registrar& Registrar::operator=(Registrar&&) noexcept = default;

bool Registrar::has_reference() const { return impl_->have_ref; }

void Registrar::set_reference(const cv::Mat& reference) {
  impl_->roi = detail::checked_roi(reference, options_.roi, "reference");
  const RegistrationMethod m = options_.method;
  if (m == RegistrationMethod::Phase || m == RegistrationMethod::Consensus)
    impl_->phase.set_reference(reference, impl_->roi);
  if (impl_->keypoints) impl_->keypoints->set_reference(reference, impl_->roi);
  // The guard needs 64x64 px (32 px quadrants); smaller regions are left to phase correlation.
  if (impl_->guard && !QuadrantGuard::fits(impl_->roi)) {
    impl_->guard = false;
    impl_->quadrants.reset();
  }
  if (impl_->guard) impl_->quadrants->set_reference(reference, impl_->roi);
  // Log-polar needs 32x32 px; a smaller region is refused when (if ever) it is asked for.
  if (impl_->log_polar && impl_->roi.width >= 32 && impl_->roi.height >= 32)
    impl_->log_polar->set_reference(reference, impl_->roi);
  impl_->size = reference.size();
  impl_->have_ref = true;
}

Registration Registrar::register_frame(const cv::Mat& current) {
  if (!impl_->have_ref) throw std::logic_error("registration: set_reference() first");
  detail::checked_roi(current, impl_->roi, "current");
  const auto t0 = std::chrono::steady_clock::now();
  auto finish = [&](Registration& res) -> Registration& {
    res.elapsed_ms =
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    return res;
  };
  const RegistrationMethod m = options_.method;
  if (is_keypoint(m)) return impl_->keypoints->estimate(current);
  auto log_polar = [&] {
    if (current.size() != impl_->size)
      throw std::invalid_argument("registration: current and reference differ in size");
    if (impl_->roi.width < 32 || impl_->roi.height < 32)
      throw std::invalid_argument("log-polar: region must be at least 32x32 px");
    return impl_->log_polar->estimate(current);
  };
  if (m == RegistrationMethod::LogPolar) return log_polar();

  // Rotation or scale beyond what phase correlation's translation survives (guard options).
  const RotationGuardOptions& g = options_.rotation_guard;
  std::optional<detail::RotationScale> turned;
  const char* seen_by = "the quadrants' shifts";
  if (impl_->guard) {
    std::optional<detail::RotationScale> q = impl_->quadrants->estimate(current);
    if (!q) seen_by = "the log-polar spectrum";
    detail::RotationScale rs =
        q ? *q : impl_->log_polar->rotation_scale(detail::to_float(current, impl_->roi));
    rs.rotation_deg = fold_half_turn(rs.rotation_deg);
    // Neither estimate significant says nothing about rotation; phase correlation decides.
    if (rs.ok && (std::abs(rs.rotation_deg) > g.max_rotation_deg ||
                  std::abs(rs.scale - 1) > g.max_scale_change))
      turned = rs;
    // The quadrants read rotations of a degree or more up to 16 % low (measured at 1-4 deg); the
    // spectrum measures those to a few hundredths of a degree (0.016 deg at 1 deg).
    if (turned && q) {
      detail::RotationScale sp =
          impl_->log_polar->rotation_scale(detail::to_float(current, impl_->roi));
      sp.rotation_deg = fold_half_turn(sp.rotation_deg);
      if (sp.ok && std::abs(sp.rotation_deg) >= 0.5) {
        turned = sp;
        seen_by = "the log-polar spectrum, after the quadrants' shifts";
      }
    }
  }
  const std::string detected =
      turned ? rotation_text(turned->rotation_deg, turned->scale) + " seen by " + seen_by +
                   " (phase correlation is trusted up to " + detail::fmt(g.max_rotation_deg, 2) +
                   " deg and " + detail::fmt(100 * g.max_scale_change, 2) + " % scale)"
             : std::string();
  auto refuse = [&](Registration& r, std::string why) -> Registration& {
    r.ok = false;
    r.reason = std::move(why);
    r.H = cv::Matx33d::eye();
    decompose_homography(r, {0, 0});
    return finish(r);
  };

  if (m == RegistrationMethod::Phase) {
    if (!turned) return impl_->phase.estimate(current);
    Registration r;
    r.method = "phase";
    if (!g.use_log_polar) return refuse(r, detected);
    r = log_polar();
    r.note = detected + "; registered by log-polar";
    if (!r.ok) return refuse(r, detected + ", and log-polar refused: " + r.reason);
    return finish(r);
  }

  // Consensus. Without rotation: phase correlation and ORB must agree on the translation. With
  // rotation or scale (seen by the guard or by ORB): log-polar and ORB, the two rotation-capable
  // methods, must agree on translation and rotation.
  Registration k = impl_->keypoints->estimate(current);
  const bool keypoints_turned =
      k.ok && std::abs(k.rotation_deg) > options_.consensus.max_rotation_deg;
  const bool rotated = turned || keypoints_turned;
  Registration p = rotated ? log_polar() : impl_->phase.estimate(current);
  const std::string pname = rotated ? "log-polar" : "phase";
  Registration out = p;
  out.method = "consensus";
  out.matches = k.matches;
  out.inliers = k.inliers;
  if (rotated)
    out.note = (turned ? detected : "orb sees " + rotation_text(k.rotation_deg, k.scale)) +
               "; log-polar and orb compared";
  if (!p.ok || !k.ok)
    return refuse(out, !p.ok ? pname + " refused: " + p.reason : "keypoints refused: " + k.reason);
  const double d = std::hypot(p.dx_px - k.dx_px, p.dy_px - k.dy_px);
  const double dr = std::abs(p.rotation_deg - k.rotation_deg);
  const bool disagree = d > options_.consensus.max_translation_disagreement_px ||
                        (rotated && dr > options_.consensus.max_rotation_disagreement_deg);
  if (disagree) {
    return refuse(out, pname + " (" + detail::fmt(p.dx_px, 3) + ", " + detail::fmt(p.dy_px, 3) +
                           ", " + detail::fmt(p.rotation_deg, 3) + " deg) and orb (" +
                           detail::fmt(k.dx_px, 3) + ", " + detail::fmt(k.dy_px, 3) + ", " +
                           detail::fmt(k.rotation_deg, 3) + " deg) disagree by " +
                           detail::fmt(d, 3) + " px, " + detail::fmt(dr, 3) + " deg");
  }
  return finish(out);  // phase correlation's (or log-polar's) geometry, the more accurate one
}

Registration register_images(const cv::Mat& reference, const cv::Mat& current,
                             const RegistrationOptions& options) {
  if (reference.size() != current.size())
    throw std::invalid_argument("registration: reference (" + std::to_string(reference.cols) + "x" +
                                std::to_string(reference.rows) + ") and current (" +
                                std::to_string(current.cols) + "x" + std::to_string(current.rows) +
                                ") differ in size");
  const auto t0 = std::chrono::steady_clock::now();
  Registrar reg(options);
  reg.set_reference(reference);
  Registration r = reg.register_frame(current);
  r.elapsed_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  return r;
}

}  // namespace semservo::vision

// Registration front end: method names, homography decomposition, the reusable engine and the
// consensus of phase correlation and keypoints.
#include "semservo/vision/registration.hpp"

#include <chrono>
#include <cmath>
#include <optional>
#include <stdexcept>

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
    {RegistrationMethod::Phase, "phase"},         {RegistrationMethod::LogPolar, "logpolar"},
    {RegistrationMethod::Orb, "orb"},             {RegistrationMethod::Akaze, "akaze"},
    {RegistrationMethod::Sift, "sift"},           {RegistrationMethod::FastBrief, "fast-brief"},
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
  throw std::invalid_argument("unknown registration method '" + std::string(name) + "' (one of " + all + ")");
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

struct Registrar::Impl {
  explicit Impl(const RegistrationOptions& o) : phase(o.phase) {}
  PhaseCorrelator phase;
  std::optional<detail::KeypointEngine> keypoints;
  cv::Mat reference;  // for log-polar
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
  if (m == RegistrationMethod::LogPolar) impl_->reference = reference.clone();
  impl_->have_ref = true;
}

Registration Registrar::register_frame(const cv::Mat& current) {
  if (!impl_->have_ref) throw std::logic_error("registration: set_reference() first");
  detail::checked_roi(current, impl_->roi, "current");
  const auto t0 = std::chrono::steady_clock::now();
  const RegistrationMethod m = options_.method;
  if (m == RegistrationMethod::Phase) return impl_->phase.estimate(current);
  if (is_keypoint(m)) return impl_->keypoints->estimate(current);
  if (m == RegistrationMethod::LogPolar) {
    if (current.size() != impl_->reference.size())
      throw std::invalid_argument("registration: current and reference differ in size");
    return register_log_polar(impl_->reference, current, impl_->roi, options_.log_polar, options_.phase);
  }
  // Consensus: both must succeed and agree on the translation; keypoints must see no rotation
  // (phase correlation assumes a pure translation).
  Registration p = impl_->phase.estimate(current);
  Registration k = impl_->keypoints->estimate(current);
  Registration out = p;
  out.method = "consensus";
  out.matches = k.matches;
  out.inliers = k.inliers;
  out.elapsed_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  if (!p.ok || !k.ok) {
    out.ok = false;
    out.H = cv::Matx33d::eye();
    out.reason = !p.ok ? "phase correlation refused: " + p.reason : "keypoints refused: " + k.reason;
    decompose_homography(out, {0, 0});
    out.dx_px = out.dy_px = 0;
    return out;
  }
  const double d = std::hypot(p.dx_px - k.dx_px, p.dy_px - k.dy_px);
  if (d > options_.consensus.max_translation_disagreement_px ||
      std::abs(k.rotation_deg) > options_.consensus.max_rotation_deg) {
    out.ok = false;
    out.reason = "phase (" + detail::fmt(p.dx_px, 3) + ", " + detail::fmt(p.dy_px, 3) + ") and orb (" +
                 detail::fmt(k.dx_px, 3) + ", " + detail::fmt(k.dy_px, 3) + ", " +
                 detail::fmt(k.rotation_deg, 3) + " deg) disagree by " + detail::fmt(d, 3) + " px";
    out.H = cv::Matx33d::eye();
    out.dx_px = out.dy_px = 0;
    return out;
  }
  return out;  // phase correlation's translation, the more accurate of the two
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
  r.elapsed_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  return r;
}

}  // namespace semservo::vision

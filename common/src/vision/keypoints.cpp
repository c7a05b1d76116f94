// Keypoint registration (thesis section 3.4.3): detection, description, nearest-neighbour
// matching with a ratio test, RANSAC homography (the thesis' five steps), sub-pixel refinement.
#include <algorithm>
#include <chrono>
#include <climits>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

#include <opencv2/calib3d.hpp>
#include <opencv2/features2d.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/video/tracking.hpp>

#include "registration_engines.hpp"
#include "registration_internal.hpp"

namespace semservo::vision::detail {

cv::Mat to_normalised_u8(const cv::Mat& image, cv::Rect roi) {
  // Statistics and conversion straight from the stored type (8/16-bit or float): a float copy
  // first would cost more than the rest.
  cv::Mat region = image(roi);
  if (region.depth() != CV_8U && region.depth() != CV_16U && region.depth() != CV_32F)
    region = to_float(image, roi);
  cv::Scalar mean, sd;
  cv::meanStdDev(region, mean, sd);
  const double scale = sd[0] > 0 ? 40.0 / sd[0] : 0.0;
  cv::Mat u8;
  region.convertTo(u8, CV_8U, scale, 128.0 - scale * mean[0]);
  return u8;
}

namespace {

/// Hamming distance of two binary descriptors of `words` 64-bit words.
inline int hamming(const std::uint64_t* a, const std::uint64_t* b, int words) {
  int d = 0;
  for (int k = 0; k < words; ++k) d += __builtin_popcountll(a[k] ^ b[k]);
  return d;
}

}  // namespace

std::vector<std::vector<cv::DMatch>> knn2_hamming(const cv::Mat& query, const cv::Mat& train) {
  // The two nearest neighbours of each query row among the train rows, as
  // cv::BFMatcher(NORM_HAMMING).knnMatch(query, train, 2) (a tie for the best gives equal
  // distances, which the ratio test refuses whichever index is kept), without its distance
  // matrix: a few times faster on 500 x 500 ORB descriptors.
  std::vector<std::vector<cv::DMatch>> out(static_cast<size_t>(query.rows));
  if (train.cols != query.cols || train.empty()) return out;
  const int words = (query.cols + 7) / 8;  // zero-padded to whole words (AKAZE: 61 bytes)
  std::vector<std::uint64_t> q(static_cast<size_t>(query.rows) * words),
      t(static_cast<size_t>(train.rows) * words);
  for (int i = 0; i < query.rows; ++i)
    std::memcpy(&q[static_cast<size_t>(i) * words], query.ptr(i), query.cols);
  for (int j = 0; j < train.rows; ++j)
    std::memcpy(&t[static_cast<size_t>(j) * words], train.ptr(j), train.cols);
  for (int i = 0; i < query.rows; ++i) {
    const std::uint64_t* a = &q[static_cast<size_t>(i) * words];
    int d0 = INT_MAX, d1 = INT_MAX, j0 = -1, j1 = -1;
    for (int j = 0; j < train.rows; ++j) {
      const int d = hamming(a, &t[static_cast<size_t>(j) * words], words);
      if (d < d0) {
        d1 = d0;
        j1 = j0;
        d0 = d;
        j0 = j;
      } else if (d < d1) {
        d1 = d;
        j1 = j;
      }
    }
    auto& m = out[static_cast<size_t>(i)];
    m.emplace_back(i, j0, static_cast<float>(d0));
    if (j1 >= 0) m.emplace_back(i, j1, static_cast<float>(d1));
  }
  return out;
}

KeypointEngine::KeypointEngine(RegistrationMethod method, KeypointOptions options,
                               PhaseCorrelationOptions phase)
    : method_(method), options_(std::move(options)), phase_(phase), refiner_(phase) {
  if (options_.model != "homography" && options_.model != "affine" &&
      options_.model != "similarity")
    throw std::invalid_argument("keypoints: model must be homography, affine or similarity (got '" +
                                options_.model + "')");
  if (options_.subpixel && (options_.subpixel_window_px < 7 || options_.subpixel_threshold_px <= 0))
    throw std::invalid_argument(
        "keypoints: subpixel_window_px must be >= 7 and subpixel_threshold_px > 0");
  if (options_.ratio <= 0 || options_.ratio > 1)
    throw std::invalid_argument("keypoints: ratio must be in (0, 1]");
  switch (method_) {
    case RegistrationMethod::Orb:
      detector_ = cv::ORB::create(options_.max_features, 1.2f, options_.pyramid_levels);
      extractor_ = detector_;
      norm_ = cv::NORM_HAMMING;
      break;
    case RegistrationMethod::Akaze:
      detector_ = cv::AKAZE::create();
      extractor_ = detector_;
      norm_ = cv::NORM_HAMMING;
      break;
    case RegistrationMethod::Sift:
      detector_ = cv::SIFT::create(options_.max_features);
      extractor_ = detector_;
      norm_ = cv::NORM_L2;
      break;
    case RegistrationMethod::FastBrief:
      // BRIEF lives in opencv_contrib's xfeatures2d, which Debian's OpenCV 4.6 does not ship:
      // FAST corners are described with ORB's steered BRIEF (rBRIEF) instead.
      detector_ = cv::FastFeatureDetector::create(20, true);
      extractor_ = cv::ORB::create(options_.max_features, 1.2f, options_.pyramid_levels);
      norm_ = cv::NORM_HAMMING;
      break;
    default:
      throw std::invalid_argument("keypoints: not a keypoint method");
  }
  matcher_ = cv::BFMatcher::create(norm_, false);
}

void KeypointEngine::detect(const cv::Mat& u8, std::vector<cv::KeyPoint>& kps, cv::Mat& desc,
                            cv::Mat& smooth) {
  // Noise at 15-20 dB makes raw corners unrepeatable; a 1 px Gaussian keeps the grains.
  cv::GaussianBlur(u8, smooth, cv::Size(0, 0), 1.0);
  kps.clear();
  if (detector_ == extractor_) {
    detector_->detectAndCompute(smooth, cv::noArray(), kps, desc);
  } else {
    detector_->detect(smooth, kps);
    cv::KeyPointsFilter::retainBest(kps, options_.max_features);
    extractor_->compute(smooth, kps, desc);
  }
}

cv::Mat KeypointEngine::fit_model(const std::vector<cv::Point2f>& src,
                                  const std::vector<cv::Point2f>& dst, double threshold_px,
                                  std::vector<unsigned char>& mask) const {
  // Steps 1-4: RANSAC on random minimal sets; step 5: least squares on the consensus set (OpenCV
  // refines every model on its inliers with Levenberg-Marquardt).
  if (options_.model == "homography")
    return cv::findHomography(src, dst, cv::RANSAC, threshold_px, mask, 2000, 0.995);
  if (options_.model == "affine")
    return cv::estimateAffine2D(src, dst, mask, cv::RANSAC, threshold_px, 2000, 0.995);
  return cv::estimateAffinePartial2D(src, dst, mask, cv::RANSAC, threshold_px, 2000, 0.995);
}

void KeypointEngine::set_reference(const cv::Mat& reference, cv::Rect roi) {
  roi_ = checked_roi(reference, roi, "reference");
  detect(to_normalised_u8(reference, roi_), ref_kps_, ref_desc_, ref_smooth_);
  // Refinement blocks, each with its reference spectrum cached: a quarter of the ROI's size,
  // centred at the four quarter points and the centre (lever arm for rotation, a fifth of the
  // pixels of the ROI).
  blocks_.clear();
  block_rects_.clear();
  const int bw = roi_.width / 4, bh = roi_.height / 4;
  if (options_.refine && bw >= 32 && bh >= 32) {
    PhaseCorrelationOptions bo = phase_;
    bo.min_peak_significance = std::min(bo.min_peak_significance, 6.0);
    const double centres[5][2] = {
        {0.25, 0.25}, {0.75, 0.25}, {0.5, 0.5}, {0.25, 0.75}, {0.75, 0.75}};
    for (const auto& c : centres) {
      const cv::Rect b(roi_.x + static_cast<int>(c[0] * roi_.width) - bw / 2,
                       roi_.y + static_cast<int>(c[1] * roi_.height) - bh / 2, bw, bh);
      blocks_.emplace_back(bo);
      blocks_.back().set_reference(reference, b);
      block_rects_.push_back(b);
    }
  }
  refiner_.set_reference(reference, roi_);
  have_ref_ = true;
}

Registration KeypointEngine::estimate(const cv::Mat& current) {
  const auto t0 = std::chrono::steady_clock::now();
  if (!have_ref_) throw std::logic_error("keypoints: no reference set");
  const cv::Rect r = checked_roi(current, roi_, "current");
  Registration out;
  out.method = std::string(registration_method_name(method_));
  auto finish = [&](Registration& res) -> Registration& {
    res.elapsed_ms =
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    return res;
  };
  std::vector<cv::KeyPoint> kps;
  cv::Mat desc, smooth;
  detect(to_normalised_u8(current, r), kps, desc, smooth);
  if (ref_kps_.size() < 4 || kps.size() < 4 || ref_desc_.empty() || desc.empty()) {
    out.reason = "too few keypoints (reference " + std::to_string(ref_kps_.size()) + ", current " +
                 std::to_string(kps.size()) + ")";
    return finish(out);
  }
  // Nearest neighbour in descriptor space (eq. 3.22), kept when clearly better than the second.
  std::vector<std::vector<cv::DMatch>> knn;
  if (norm_ == cv::NORM_HAMMING && ref_desc_.type() == CV_8U && desc.type() == CV_8U)
    knn = knn2_hamming(ref_desc_, desc);
  else
    matcher_->knnMatch(ref_desc_, desc, knn, 2);
  std::vector<cv::Point2f> src, dst;
  for (const auto& m : knn) {
    if (m.size() < 2 || m[0].distance < options_.ratio * m[1].distance) {
      if (m.empty()) continue;
      src.push_back(ref_kps_[static_cast<size_t>(m[0].queryIdx)].pt);
      dst.push_back(kps[static_cast<size_t>(m[0].trainIdx)].pt);
    }
  }
  out.matches = static_cast<int>(src.size());
  if (src.size() < static_cast<size_t>(std::max(4, options_.min_inliers))) {
    out.reason = "too few matches after the ratio test (" + std::to_string(src.size()) + ")";
    return finish(out);
  }
  std::vector<unsigned char> mask;
  cv::Mat model = fit_model(src, dst, options_.ransac_threshold_px, mask);
  int inliers = 0;
  for (unsigned char v : mask) inliers += v ? 1 : 0;
  out.inliers = inliers;
  out.confidence = inliers;
  if (model.empty() || inliers < options_.min_inliers) {
    out.reason = "too few RANSAC inliers (" + std::to_string(inliers) + " of " +
                 std::to_string(src.size()) + " matches)";
    return finish(out);
  }
  model.convertTo(model, CV_64F);
  if (options_.subpixel) {
    // Sub-pixel correspondences: keep each reference corner where it is and re-locate it in the
    // current image by Lucas-Kanade, starting where the model puts it (within a pixel or two).
    // On the simulator's 3-6 dB drift frames the corners' own positions are good to ~0.6 px per
    // axis, the tracked ones to ~0.1 px, so the model fitted again on them at a tight threshold
    // carries ~5x less noise.
    cv::Mat M = cv::Mat::eye(3, 3, CV_64F);
    model.copyTo(M.rowRange(0, model.rows));
    const int w = std::max(7, options_.subpixel_window_px | 1);
    // Lucas-Kanade moves a window without deforming it: fine while the model's rotation and
    // scale move the window's edge by less than 0.1 px against its centre (about 0.4 deg for a
    // 31 px window). Beyond that the current image is first mapped onto the reference grid by
    // the model (eq. 3.21), tracked there, and the result mapped back.
    const double deformation =
        std::max({std::abs(M.at<double>(0, 0) - 1), std::abs(M.at<double>(0, 1)),
                  std::abs(M.at<double>(1, 0)), std::abs(M.at<double>(1, 1) - 1)});
    const bool prewarp = deformation * (w / 2) > 0.1;
    std::vector<cv::Point2f> predicted, tracked;
    cv::Mat target = smooth;
    if (prewarp) {
      cv::warpPerspective(smooth, target, M, smooth.size(), cv::INTER_LINEAR | cv::WARP_INVERSE_MAP,
                          cv::BORDER_REFLECT);
      predicted = src;
    } else {
      cv::perspectiveTransform(src, predicted, M);
    }
    tracked = predicted;
    std::vector<unsigned char> status;
    std::vector<float> err;
    cv::calcOpticalFlowPyrLK(
        ref_smooth_, target, src, tracked, status, err, cv::Size(w, w), 0,
        cv::TermCriteria(cv::TermCriteria::COUNT | cv::TermCriteria::EPS, 30, 0.001),
        cv::OPTFLOW_USE_INITIAL_FLOW);
    std::vector<cv::Point2f> s2, d2;
    const double max_move = 2 * options_.ransac_threshold_px;
    for (size_t i = 0; i < src.size(); ++i)
      if (status[i] && cv::norm(tracked[i] - predicted[i]) <= max_move) {
        s2.push_back(src[i]);
        d2.push_back(tracked[i]);
      }
    if (prewarp && !d2.empty()) cv::perspectiveTransform(d2, d2, M);
    if (static_cast<int>(s2.size()) >= options_.min_inliers) {
      std::vector<unsigned char> m2;
      cv::Mat refined = fit_model(s2, d2, options_.subpixel_threshold_px, m2);
      int n2 = 0;
      for (unsigned char v : m2) n2 += v ? 1 : 0;
      // The refit stands when it keeps at least min_inliers; else the coarse model does (and the
      // block refinement below still applies).
      if (!refined.empty() && n2 >= options_.min_inliers) {
        refined.convertTo(model, CV_64F);
        out.inliers = n2;
        out.confidence = n2;
      }
    }
  }
  cv::Matx33d H_roi = cv::Matx33d::eye();
  for (int i = 0; i < model.rows; ++i)
    for (int j = 0; j < 3; ++j) H_roi(i, j) = model.at<double>(i, j);
  if (std::abs(H_roi(2, 2)) > 1e-12) H_roi *= 1.0 / H_roi(2, 2);
  const cv::Matx33d T(1, 0, r.x, 0, 1, r.y, 0, 0, 1);
  cv::Matx33d H = T * H_roi * T.inv();

  if (options_.refine) H = refine(current, H);
  out.ok = true;
  out.H = H;
  decompose_homography(out, cv::Point2d(r.x + (r.width - 1) / 2.0, r.y + (r.height - 1) / 2.0));
  return finish(out);
}

cv::Matx33d KeypointEngine::refine(const cv::Mat& current, const cv::Matx33d& H) {
  // Inverse mapping (eq. 3.21) brings the current image onto the reference grid. The residual
  // motion R there (corrected(R p) = reference(p)) is measured by sub-pixel phase correlation in
  // five blocks and fitted as a similarity, so that the keypoints' rotation error is
  // removed too; then H <- H * R. Without enough blocks, the whole-ROI translation is used.
  // Only the blocks are mapped back (a fifth of the ROI), each by the warp shifted to its corner.
  cv::Mat corrected(current.size(), current.type(), cv::Scalar(0));
  auto warp_into = [&](cv::Rect b) {
    const cv::Matx33d M = H * cv::Matx33d(1, 0, b.x, 0, 1, b.y, 0, 0, 1);
    cv::Mat out = corrected(b);
    if (M(2, 0) == 0 && M(2, 1) == 0 && M(2, 2) == 1)
      cv::warpAffine(current, out, cv::Mat(M).rowRange(0, 2), b.size(),
                     cv::INTER_LINEAR | cv::WARP_INVERSE_MAP, cv::BORDER_REFLECT);
    else
      cv::warpPerspective(current, out, cv::Mat(M), b.size(),
                          cv::INTER_LINEAR | cv::WARP_INVERSE_MAP, cv::BORDER_REFLECT);
  };
  const double max_residual_px = 3 * options_.ransac_threshold_px + 1;
  std::vector<cv::Point2f> src, dst;
  for (size_t i = 0; i < blocks_.size(); ++i) {
    warp_into(block_rects_[i]);
    const Registration b = blocks_[i].estimate(corrected);
    if (!b.ok || std::hypot(b.dx_px, b.dy_px) > max_residual_px) continue;
    const cv::Rect& r = block_rects_[i];
    const cv::Point2f c(static_cast<float>(r.x + (r.width - 1) / 2.0),
                        static_cast<float>(r.y + (r.height - 1) / 2.0));
    src.push_back(c);
    dst.push_back(c + cv::Point2f(static_cast<float>(b.dx_px), static_cast<float>(b.dy_px)));
  }
  if (src.size() >= 4) {
    std::vector<unsigned char> mask;
    const cv::Mat R = cv::estimateAffinePartial2D(src, dst, mask, cv::RANSAC, 0.25, 500, 0.99, 20);
    int n = 0;
    for (unsigned char v : mask) n += v ? 1 : 0;
    if (!R.empty() && n >= 4) {
      cv::Mat Rd;
      R.convertTo(Rd, CV_64F);
      const cv::Matx33d R3(Rd.at<double>(0, 0), Rd.at<double>(0, 1), Rd.at<double>(0, 2),
                           Rd.at<double>(1, 0), Rd.at<double>(1, 1), Rd.at<double>(1, 2), 0, 0, 1);
      return H * R3;
    }
  }
  warp_into(roi_);
  const Registration residual = refiner_.estimate(corrected);
  if (residual.ok && std::hypot(residual.dx_px, residual.dy_px) < max_residual_px)
    return H * residual.H;
  return H;
}

}  // namespace semservo::vision::detail

#pragma once
/// Directional sharpness from the image's gradient structure tensor: the gradient energy along
/// every direction theta is J(theta) = cos^2 Jxx + 2 cos sin Jxy + sin^2 Jyy, so its least and
/// greatest values are the tensor's eigenvalues. An astigmatic probe blurs most along its long
/// axis: the least directional energy measures the worst direction, whose blur
/// max(sigma_a, sigma_b) = sigma(|dz| + |A|/2) is smallest at zero residual astigmatism A for
/// any defocus dz and at the focus midway between the line foci for any A. (A round-probe score
/// such as the normalised variance can prefer a line focus once the defocus blur exceeds the
/// in-focus probe.) Pure function on cv::Mat, no I/O.
#include <opencv2/core.hpp>

namespace semservo::vision {

struct DirectionalSharpness {
  /// Least and greatest mean squared directional derivative (Scharr, grey levels per pixel),
  /// over the squared mean grey level (so brightness and contrast scale out as in the
  /// normalised variance).
  double least = 0, greatest = 0;
  double angle_deg = 0;   ///< direction of the greatest energy, -90..90 from the x axis
  double anisotropy = 0;  ///< (greatest - least) / (greatest + least), 0..1
};

/// Of an 8- or 16-bit single-channel image (or its `roi`, clipped to the image); throws
/// std::invalid_argument for an empty image, another type, or a region under 8 x 8 pixels.
/// A black image gives zeros.
DirectionalSharpness directional_sharpness(const cv::Mat& image, cv::Rect roi = {});

}  // namespace semservo::vision

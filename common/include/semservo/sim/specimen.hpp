#pragma once
/// Specimens in physical units: secondary-electron yield and height maps, rasterised on demand
/// at any pixel size from seeded procedural content (no stored images, no visible tiling).
#include <array>
#include <cmath>
#include <cstdint>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

namespace semservo::sim {

enum class SpecimenKind {
  gold_on_carbon,
  chessboard,
  microparts,
  gripper_over_parts,
  sio2_charging
};

/// Parses a preset name; throws std::invalid_argument naming the allowed values.
SpecimenKind specimen_from_name(const std::string& name);
std::string specimen_name(SpecimenKind k);

/// A raster in specimen coordinates: pixel (c, r) centre sits at origin + c*du + r*dv (um).
struct RasterGrid {
  double x0_um = 0, y0_um = 0;
  double dux_um = 1, duy_um = 0;  ///< step per column
  double dvx_um = 0, dvy_um = 1;  ///< step per row
  int cols = 0, rows = 0;
  double pixel_um() const { return std::hypot(dux_um, duy_um); }
};

/// Band-limited periodic noise tiles (zero mean, unit std), sampled bilinearly with wrap-around
/// in fixed point. Each octave has its own rotation, offset and incommensurate wavelength, so
/// the sum shows no repeat. Thread safety: immutable after construction.
class TextureBank {
 public:
  explicit TextureBank(std::uint64_t seed, int tiles = 6);
  /// Adds amp * octave(x, y) along one raster row of n pixels starting at (x0, y0) um with
  /// per-pixel step (dx, dy) um. `octave` selects tile, rotation and offset; lambda in um.
  void add_row(float* row, int n, double x0, double y0, double dx, double dy, int octave,
               double lambda_um, float amp) const;
  /// Point sample of one octave.
  float sample(double x, double y, int octave, double lambda_um) const;

 private:
  static constexpr int kN = 256;         ///< tile size (power of two)
  static constexpr double kCycles = 16;  ///< wavelength = kN / kCycles tile pixels
  std::vector<cv::Mat> tiles_;
  std::vector<std::array<double, 4>> xf_;  ///< cos, sin, ox, oy per octave
};

/// Multi-octave fractal texture description: octaves lambda_min * 2.07^k, amplitude ~ lambda^h.
struct FractalTexture {
  double lambda_min_um = 0.01;
  int octaves = 14;
  double hurst = 0.3;
  double amp = 0.2;  ///< relative std of the sum
  int first_octave_id = 0;
};

/// One specimen preset. Thread safety: immutable after construction; rasterize is const.
class Specimen {
 public:
  Specimen(SpecimenKind kind, std::uint64_t seed, double beam_kv);
  SpecimenKind kind() const { return kind_; }
  /// Heights (um above the stage reference) of the discrete surface layers that move with the
  /// stage; layer 0 is the substrate.
  const std::vector<double>& layer_heights_um() const { return layer_heights_; }
  bool insulating() const { return kind_ == SpecimenKind::sio2_charging; }
  bool has_gripper() const { return kind_ == SpecimenKind::gripper_over_parts; }
  /// Rasterises the yield of every layer into `layers` (CV_32F, coverage-weighted so that the
  /// sum over layers is the in-focus image). `occlusion` (optional, CV_32F in [0,1]) masks what
  /// lies above the specimen (the gripper). `charge` in [0,1] brightens insulators.
  void rasterize(const RasterGrid& g, std::vector<cv::Mat>& layers, const cv::Mat* occlusion,
                 double charge) const;
  /// True top-surface height (um) at a specimen point.
  double height_um(double x_um, double y_um) const;
  /// Edge-effect length (um) used at the current accelerating voltage.
  void set_beam_kv(double kv);
  double edge_um() const { return edge_um_; }
  const TextureBank& texture() const { return tex_; }

 private:
  struct Part {
    double cx, cy, c, s, hw, hh;  ///< centre, rotation cos/sin, half sizes (um)
    int layer;
  };
  void raster_particles(const RasterGrid& g, cv::Mat& layer0) const;
  void raster_chessboard(const RasterGrid& g, cv::Mat& layer0) const;
  void parts_in(double xmin, double ymin, double xmax, double ymax, std::vector<Part>& out) const;
  void raster_parts(const RasterGrid& g, std::vector<cv::Mat>& layers, double charge) const;

  SpecimenKind kind_;
  std::uint64_t seed_;
  double edge_um_ = 0.02;
  TextureBank tex_;
  std::vector<double> layer_heights_;
};

/// The microgripper (two fingers, FT-G32-like) held above the specimen, in the chamber frame.
struct GripperGeometry {
  double tip_x_um = 0, tip_y_um = 0;  ///< centre between the finger tips (chamber frame)
  double height_mm = 3.0;             ///< tip height above the stage reference
  double opening_um = 10;             ///< gap between the fingers
  double finger_width_um = 40, finger_length_um = 1500;
};

/// Rasterises gripper coverage (0..1) and yield (coverage-weighted) on a chamber-frame grid.
void rasterize_gripper(const GripperGeometry& gg, const TextureBank& tex, const RasterGrid& g,
                       cv::Mat& coverage, cv::Mat& yield);

}  // namespace semservo::sim

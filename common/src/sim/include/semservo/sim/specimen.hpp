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
  sio2_charging,
  handling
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

/// Scratch rasters the rasterising functions reuse from call to call, owned by the caller (one
/// per rendering thread), so that a Specimen stays immutable and shareable across threads.
struct RasterScratch {
  cv::Mat coarse, mid, far, up;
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

/// Specimen materials with their own secondary-electron yield curve.
enum class Material { carbon = 0, silicon, gold, sio2 };

/// Universal SE yield curve (Seiler 1983, J. Appl. Phys. 54 R1; Lin & Joy 2005), normalised to
/// its maximum: delta(E) / delta_max = 1.11 (E/E_max)^-0.35 (1 - exp(-2.3 (E/E_max)^1.35)).
double se_yield_universal(double e_kev, double e_max_kev);
/// Primary energy of the yield maximum (keV): C 0.3, Si 0.25, Au 0.8, SiO2 0.4 (Reimer,
/// Scanning Electron Microscopy, 2nd ed., table 4.3; Joy's yield database).
double se_yield_emax_kev(Material m);

/// Kanaya-Okayama electron range (um): 0.0276 A E^1.67 / (Z^0.889 rho), E in keV.
double kanaya_okayama_range_um(Material m, double e_kev);

/// Share of a pixel's SE signal that carries the contrast of the pixel's own spot (thesis 3.3.3:
/// "the surface corresponding to scan a pixel reduces"): the signal-generating region (SE2 exit
/// radius `spread_um`) overlaps the pixel by w = p^2 / (p^2 + R^2), and a fraction `f_se2` of
/// the signal comes from that region. k = 1 - f_se2 (1 - w).
double pixel_contrast_share(double pixel_um, double spread_um, double f_se2);

/// A part placed at render time (the handling preset's parts, sim::HandlingModel): centre in
/// the raster's frame (um), rotation and half side.
struct PlacedPart {
  double x_um = 0, y_um = 0, rotation_rad = 0, half_um = 3;
  int id = 0;  ///< picks the part's own texture, drawn in its frame (it moves and turns with it)
};

/// One specimen preset. Thread safety: immutable after construction; rasterize is const.
class Specimen {
 public:
  /// `part_thickness_um`: the height of the parts layer of the "handling" preset.
  Specimen(SpecimenKind kind, std::uint64_t seed, double beam_kv, double part_thickness_um = 2.5);
  SpecimenKind kind() const { return kind_; }
  /// Heights (um above the stage reference) of the discrete surface layers that move with the
  /// stage; layer 0 is the substrate.
  const std::vector<double>& layer_heights_um() const { return layer_heights_; }
  bool insulating() const { return kind_ == SpecimenKind::sio2_charging; }
  bool has_gripper() const {
    return kind_ == SpecimenKind::gripper_over_parts || kind_ == SpecimenKind::handling;
  }
  /// Rasterises the yield of every layer into `layers` (CV_32F, coverage-weighted so that the
  /// sum over layers is the in-focus image). `occlusion` (optional, CV_32F in [0,1]) masks what
  /// lies above the specimen (the gripper). `charge` in [0,1] brightens insulators. `placed`:
  /// the parts lying on the substrate of the "handling" preset (its layer 1), specimen frame.
  void rasterize(const RasterGrid& g, std::vector<cv::Mat>& layers, const cv::Mat* occlusion,
                 double charge, RasterScratch& scratch,
                 const std::vector<PlacedPart>* placed = nullptr) const;
  /// Coverage (0..1) and coverage-weighted yield of silicon parts alone, on grid g in the
  /// parts' own frame: parts carried by the gripper, rendered with it.
  void rasterize_placed(const RasterGrid& g, const std::vector<PlacedPart>& parts,
                        cv::Mat& coverage, cv::Mat& yield, RasterScratch& scratch) const;
  /// True top-surface height (um) at a specimen point.
  double height_um(double x_um, double y_um) const;
  /// Accelerating voltage: sets the edge-effect length (um) and each material's SE yield
  /// factor, delta(kV) / delta(reference kV) on the universal curve (1 at the reference).
  void set_beam_kv(double kv);
  /// The voltage at which the preset's relative yields hold (the preset's default kV).
  void set_yield_reference_kv(double kv);
  double edge_um() const { return edge_um_; }
  float yield_factor(Material m) const { return yield_k_[static_cast<std::size_t>(m)]; }
  /// Radius (um) over which the SE2 of the dominant material leave the surface at `kv`:
  /// 0.3 of the Kanaya-Okayama range, and no more than the gold particles (30 nm mean radius)
  /// on gold on carbon, where the SE2 of a particle leave through the particle.
  double se2_spread_um(double kv) const;
  /// Fraction of the SE signal that is SE2 (excited by backscattered electrons):
  /// beta eta / (1 + beta eta), beta = 2, eta of the dominant material (Au 0.48, Si 0.17,
  /// SiO2 0.15; the chessboard rig half gold, half silicon: eta 0.3).
  double se2_fraction() const;
  const TextureBank& texture() const { return tex_; }

 private:
  struct Part {
    double cx, cy, c, s, hw, hh;  ///< centre, rotation cos/sin, half sizes (um)
    int layer;
    int tex_id = -1;  ///< >= 0: texture in the part's own frame (PlacedPart::id)
  };
  void raster_particles(const RasterGrid& g, cv::Mat& layer0) const;
  void raster_chessboard(const RasterGrid& g, cv::Mat& layer0) const;
  void parts_in(double xmin, double ymin, double xmax, double ymax, std::vector<Part>& out) const;
  void raster_parts(const RasterGrid& g, std::vector<cv::Mat>& layers, double charge,
                    RasterScratch& scratch) const;
  /// Draws `parts` into their layers (occluding the layers below); with `coverage`, also
  /// accumulates their coverage there.
  void raster_part_list(const RasterGrid& g, const std::vector<Part>& parts,
                        std::vector<cv::Mat>& layers, double charge, RasterScratch& scratch,
                        cv::Mat* coverage) const;
  static std::vector<Part> to_parts(const std::vector<PlacedPart>& placed, int layer);

  SpecimenKind kind_;
  std::uint64_t seed_;
  double edge_um_ = 0.02;
  double kv_ = 15, ref_kv_ = 15;
  std::array<float, 4> yield_k_{1, 1, 1, 1};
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
/// `yield_scale` is the gripper material's kV yield factor (silicon).
void rasterize_gripper(const GripperGeometry& gg, const TextureBank& tex, const RasterGrid& g,
                       cv::Mat& coverage, cv::Mat& yield, RasterScratch& scratch,
                       float yield_scale = 1.0f);

}  // namespace semservo::sim

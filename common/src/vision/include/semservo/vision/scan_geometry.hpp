#pragma once
/// Calibration of an external scan on a chessboard (pure functions, no I/O): the square edges
/// found to sub-pixel precision, the field of view (pixel size) against the board's known
/// pitch and the deflection volts it gives, the scan coils' time constant from the line-start
/// distortion of a scan without settle, and the settle time that leaves the first pixel within
/// a tolerance. Procedure and figures: docs/instruments.md, "Simulated external scan and
/// calibration".
#include <opencv2/core.hpp>
#include <vector>

namespace semservo::vision {

/// A straight square edge crossing the image's rows (near vertical): x = pos_px + slope (y -
/// ref_row), fitted to its sub-pixel crossings of the mid grey level, band by band.
struct EdgeLine {
  double pos_px = 0;  ///< x at the reference row
  double slope = 0;   ///< dx / dy
  double rms_px = 0;  ///< scatter of the band crossings about the line
  int bands = 0;      ///< bands (of rows) that found it
};

struct EdgeSearch {
  int band_rows = 8;     ///< rows averaged into one profile (noise), edges near vertical
  int min_bands = 6;     ///< an edge must be found in at least this many bands
  double link_px = 1.5;  ///< a band's crossing joins an edge within this distance
  double ref_row = -1;   ///< row the positions are given at; < 0: the image's middle row
  /// Rows [row0, row1) searched (row1 <= 0: to the last row).
  int row0 = 0, row1 = 0;
};

/// The near-vertical edges of a chessboard image (CV_8U, CV_16U, CV_32F or CV_64F, one
/// channel), sorted by position. Each band of rows is averaged into a profile; an edge is where
/// the profile crosses the mid level between the dark and bright squares (10th and 90th
/// percentile) with at least half their difference across 3 px; crossings are linked from band
/// to band into lines (a chessboard's lines run on through the corners) and fitted, rising and
/// falling crossings with their own offset (a metal film's bright rim shifts them apart) and the
/// position taken midway.
/// Throws std::invalid_argument for an empty or multi-channel image.
std::vector<EdgeLine> chessboard_edges_x(const cv::Mat& img, const EdgeSearch& search = {});
/// The near-horizontal edges: chessboard_edges_x of the transposed image (pos_px is y).
std::vector<EdgeLine> chessboard_edges_y(const cv::Mat& img, const EdgeSearch& search = {});

/// Edges of a regular grid: pos_n = offset + n * spacing_px, n the edge's index.
struct PitchFit {
  double spacing_px = 0;  ///< distance between neighbouring edges along the axis (px)
  double offset_px = 0;
  double rms_px = 0;  ///< residual of the edges about the grid
  int edges = 0;      ///< edges on the grid (others left out)
};
/// Fits a grid to edge positions: the spacing from the median neighbour distance, each edge
/// given its integer index, edges more than 0.25 spacing off the grid left out, then least
/// squares. Throws std::invalid_argument with fewer than 3 positions.
PitchFit fit_pitch(const std::vector<double>& positions_px);

/// Pixel size (um) along the axis of a chessboard whose squares have side `pitch_um`, from the
/// edges of one axis: the grid spacing across the rows times cos of the edges' tilt.
double pixel_size_um(const std::vector<EdgeLine>& edges, double pitch_um);

/// The half deflection voltage that spans the full field: a scan with `assumed_half_v` over
/// `width_px` pixels measured `pixel_um`, so it covered width_px pixel_um; the field at that
/// magnification is `field_width_um` wide. Throws std::invalid_argument on a non-positive input.
double calibrated_half_v(double assumed_half_v, int width_px, double pixel_um,
                         double field_width_um);

/// One line of a raster scan as the DAQ plays it: `settle` AO samples before the first pixel,
/// `width` pixels of one AO sample each (period_ns), ai_per_ao AI samples averaged per pixel,
/// line after line. The settle is a run-up that continues the ramp (the beam reaches the first
/// pixel at line speed) or, with run_up false, a hold on the first pixel (scan::ScanPlan's
/// settle): a hold leaves the ramp's own start transient, tau / period px decaying along the
/// line, whatever its length.
struct LineScan {
  int width = 512;
  int settle = 0;
  double period_ns = 1000;
  int ai_per_ao = 1;
  bool run_up = true;
};

/// Where the beam is (px; pixel i's nominal position is i) while each pixel of a line is
/// sampled, in the periodic steady state of line after line, with a first-order lag `tau_ns`
/// behind the zero-order-hold AO samples: x' = (target - x) / tau, each AI sample taken at its
/// middle.
std::vector<double> lagged_pixel_positions(const LineScan& line, double tau_ns);

struct TauFit {
  double tau_ns = 0;
  double rms_px = 0;  ///< residual of the matched edges
  int edges = 0;      ///< edges of the fast scan matched
};
/// The coil time constant from the same field scanned twice: `reference` edges with a settle
/// long enough to leave no line-start transient, `fast` edges of a scan with no (or a short)
/// settle, whose first columns the lag compresses. For a trial tau the lag model
/// (lagged_pixel_positions) maps each fast edge's column to the specimen and back to the
/// reference scan's column; the tau whose prediction lands on the reference edges best (least
/// squares, edges matched to the nearest, a coarse log grid over [tau_min_ns, tau_max_ns] then a
/// golden-section refinement) is returned. Throws std::invalid_argument without edges.
TauFit fit_coil_tau(const std::vector<double>& reference_px, const LineScan& reference,
                    const std::vector<double>& fast_px, const LineScan& fast,
                    double tau_min_ns = 100, double tau_max_ns = 1e6);

/// The shortest line settle (run-up AO samples; a hold cannot do it when tau is not much
/// shorter than the period, see LineScan) after which the line-start transient is at most
/// `max_error_px` at the first pixel: the flyback leaves the beam width - 1 + n px from where it
/// should be at the run-up's start and that decays as exp(-t / tau), so the smallest n with
/// (width - 1 + n) exp(-n period / tau) <= max_error_px. Throws std::invalid_argument on a
/// non-positive period, width or tolerance.
int settle_samples_for(double tau_ns, double period_ns, int width_px, double max_error_px = 0.05);

}  // namespace semservo::vision

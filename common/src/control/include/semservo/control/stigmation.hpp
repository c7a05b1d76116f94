#pragma once
/// Stigmation (and the fine focus that goes with it) as line searches over one setting at a time
/// (docs/tasks.md, "autostigmate"). Pure: the caller sets the proposed value, scans a fresh frame,
/// scores it and observes the score. No I/O.
///
/// Why line searches work here: at the focus midway between the two line foci the probe is
/// round and grows with the residual astigmatism |A - k s|, whose square is a sum of one term per
/// stigmator axis, so the sharpness peaks at each axis' best setting whatever the other one is
/// (the peak is only flatter while the other axis is far off). Away from that focus a line
/// focus can outscore the round probe, so the focus is searched finely between stigmator passes.
#include <limits>
#include <optional>
#include <string>
#include <vector>

namespace semservo::control {

/// One scored setting of a line search.
struct LineSample {
  double x = 0;
  double score = 0;
};

/// The peak of a line of scores: the vertex of a least-squares parabola through the samples in
/// the upper half of the line's score range (at least the best sample and its neighbours),
/// limited to the span of those samples; the best sample where no downward parabola fits.
struct LinePeak {
  double x = std::numeric_limits<double>::quiet_NaN();
  double best_score = 0;    ///< highest score seen on the line
  double lowest_score = 0;  ///< lowest score seen on the line
  /// Samples below the best one on both sides of x: the optimum lies inside the line.
  bool bracketed = false;
  /// (best - lowest) / best: how much the setting changes the image over the line.
  double contrast = 0;
};
LinePeak fit_line_peak(const std::vector<LineSample>& samples);

/// A 1-D search over [lo, hi]: `points` equally spaced settings over centre +- half_width
/// (clamped to the range), then, while the best sample sits at an end of the line away from the
/// range limit, one more setting a spacing beyond it (at most `max_extend` of them).
class LineSearch {
 public:
  LineSearch(double centre, double half_width, int points, double lo, double hi,
             int max_extend = 2);
  /// The next setting to score, or nothing when the line is done.
  std::optional<double> next();
  void observe(double x, double score);
  LinePeak peak() const { return fit_line_peak(samples_); }
  const std::vector<LineSample>& samples() const { return samples_; }
  /// Settings still to be proposed at most (the planned ones plus the extensions left).
  int frames_left() const;

 private:
  std::vector<double> pending_;
  std::vector<LineSample> samples_;
  double spacing_, lo_, hi_;
  int extend_left_;
};

/// Which setting a line of the schedule searches.
enum class StigAxis { focus, stigmator_x, stigmator_y };
const char* to_string(StigAxis a);

/// One line of a schedule: the axis and the half-width searched around its current best value
/// (focus in focus steps, stigmators in %).
struct StigLine {
  StigAxis axis = StigAxis::stigmator_x;
  double half_width = 0;
  int points = 5;
};

struct StigmationOptions {
  std::vector<StigLine> schedule;  ///< in order
  double stig_min = -100, stig_max = 100;
  double focus_min = 573, focus_max = 1218;  ///< fractional focus steps
  int max_frames = 30;  ///< frames the lines may use (extensions only within it)
  /// Refuse when no stigmator line changes the sharpness by this fraction of its best score
  /// (a featureless field, or a texture the probe shape does not change).
  double min_contrast = 0.03;
};

/// The result of a schedule.
struct StigmationResult {
  bool ok = false;
  double stigmator_x = 0, stigmator_y = 0, focus = std::numeric_limits<double>::quiet_NaN();
  /// Every axis' last line bracketed its peak.
  bool bracketed = false;
  /// min over the last stigmator lines of contrast / (contrast + min_contrast) x (bracketed):
  /// near 1 for a deep, bracketed peak, 0.5 at the refusal threshold, 0 unbracketed.
  double confidence = 0;
  int frames = 0;
  std::string reason;  ///< why it refused (empty when ok)
};

/// Runs a schedule of line searches; each line is centred on its axis' best value so far.
class StigmationSearch {
 public:
  /// `focus` may be NaN when the schedule has no focus line.
  StigmationSearch(StigmationOptions options, double stigmator_x, double stigmator_y, double focus);
  /// The next settings to scan (all three, one changed), or nothing when the schedule is done.
  struct Proposal {
    StigAxis axis;
    double value;
    double stigmator_x, stigmator_y, focus;
  };
  std::optional<Proposal> next();
  /// The score of a frame scanned at the last proposal; throws std::invalid_argument when it is
  /// not finite.
  void observe(double score);
  /// Valid once next() returned nothing.
  StigmationResult result() const;
  /// Settings of the current best estimate.
  double value(StigAxis a) const;

 private:
  void start_line();
  void finish_line();

  StigmationOptions opt_;
  double best_[3];
  std::size_t line_ = 0;
  std::optional<LineSearch> search_;
  std::optional<Proposal> asked_;
  int frames_ = 0;
  double max_stig_contrast_ = 0;
  double last_conf_[3] = {0, 0, 0};
  bool last_bracketed_[3] = {true, true, true};
  bool done_ = false;
};

}  // namespace semservo::control

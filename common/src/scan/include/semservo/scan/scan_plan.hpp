#pragma once
/// The external scan generator (pure code, no I/O): from the scan parameters (the scan area as
/// the Point Electronic DISS5 defines it, dwell, repeats, oversampling, rotation, beam shift,
/// settle time, serpentine) it builds the X/Y deflection waveform in blocks of whole lines, and
/// reduces the detector samples back to pixels. A DAQ (hw::StreamingDaq) plays the waveform;
/// the image server's external-scan backend composes the two.
#include <array>
#include <cstddef>
#include <cstdint>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include <opencv2/core.hpp>

#include "semservo/core/error.hpp"

namespace semservo::scan {

/// The scan area on a raster of width x height positions over the whole field (DISS5: XOffset,
/// YOffset, XRep, YRep, XStep, YStep; up to 16384 x 16384).
struct ScanArea {
  int width = 512, height = 512;   ///< raster over the full field
  int x_offset = 0, y_offset = 0;  ///< first raster position scanned
  int x_rep = 0, y_rep = 0;        ///< pixels per line, lines (0: to the raster edge)
  int x_step = 1, y_step = 1;      ///< raster positions between two pixels
};

struct ScanSettings {
  ScanArea area;
  double dwell_ns = 360;    ///< per pixel
  int line_repeat = 1;      ///< each line scanned n times in a row, averaged
  int frame_repeat = 1;     ///< the frame scanned n times, averaged
  int oversampling = 1;     ///< detector samples per pixel, averaged
  double rotation_deg = 0;  ///< scan rotation about the field centre, in the waveform
  std::array<double, 2>
      shift{};                 ///< beam shift, fraction of the half field (x, y), in the waveform
  double settle_ns = 0;        ///< line settle: the beam waits at each line start; dropped
  double frame_settle_ns = 0;  ///< before the first line of a frame; dropped
  bool serpentine = false;     ///< odd lines right to left (reduced back to left to right)
  /// The line settle as a run-up: the settle samples continue the line's ramp before its first
  /// pixel (the beam reaches it at line speed, as the coils' lag needs on a fast scan) instead
  /// of holding on it (Odemis); the run-up's points count against the safe range.
  bool settle_run_up = false;
  int bit_depth = 8;  ///< 8 or 16
  /// Detector signal -> grey when the column does not apply brightness/contrast itself:
  /// grey = clamp(((v - ai_min) / (ai_max - ai_min) - 0.5) * gain + 0.5 + offset) * full scale.
  double offset = 0, gain = 1;
};

/// Deflection voltages that put the beam on the field's edges at one magnification: x = centre
/// +- half_x_v spans the full field width (y likewise; a negative half flips the axis).
struct FieldVolts {
  double centre_x_v = 0, centre_y_v = 0;
  double half_x_v = 4.85, half_y_v = 4.85;
};

/// Field of view <-> voltage by magnification: a table of (magnification, FieldVolts) rows,
/// interpolated in log(magnification) between rows and held flat outside them. File format:
/// TOML, documented in docs/instruments.md.
class FieldCalibration {
 public:
  static core::Result<FieldCalibration> from_toml_string(std::string_view text);
  static core::Result<FieldCalibration> from_toml_file(const std::string& path);
  /// One row for every magnification (the deflection amplifier scales with magnification).
  static FieldCalibration uniform(FieldVolts v);
  /// Throws std::invalid_argument without rows or for a magnification that is not > 0.
  FieldVolts at(double magnification) const;
  /// The file format from_toml_string reads; every value round-trips exactly.
  std::string to_toml() const;

  struct Row {
    double magnification;
    FieldVolts volts;
  };
  std::vector<Row> rows;
};

/// The scan input's safe range per axis: no waveform sample may leave it.
struct SafeRange {
  double min_v = -10, max_v = 10;
};

/// The DAQ limits the plan must respect (from hw::DaqCapabilities).
struct DaqTiming {
  double min_ao_period_ns = 500;
  double min_ai_period_ns = 500;  ///< one AI scan of every detector channel
  double period_quantum_ns = 10;
  std::size_t max_block_samples = std::size_t{1} << 22;  ///< AO samples per block, cap
};

/// A frame's scan, fixed by make(): geometry, timing and blocks. One AO sample per pixel (and
/// per settle position); oversampling AI samples per AO sample.
class ScanPlan {
 public:
  /// Refuses, naming the parameter and the limit: an area outside the raster, a dwell too short
  /// for the DAQ (the shortest possible dwell named), a waveform that would leave `safe`, and
  /// any impossible value.
  static core::Result<ScanPlan> make(const ScanSettings& s, const FieldVolts& field,
                                     const std::array<SafeRange, 2>& safe, const DaqTiming& daq);

  const ScanSettings& settings() const { return s_; }
  const FieldVolts& field() const { return field_; }
  int out_width() const { return out_w_; }
  int out_height() const { return out_h_; }
  /// = dwell, rounded to oversampling x the quantum (the AI period is a whole number of quanta).
  double ao_period_ns() const { return ao_period_ns_; }
  double ai_period_ns() const { return ao_period_ns_ / s_.oversampling; }
  int ai_per_ao() const { return s_.oversampling; }
  int settle_samples() const { return settle_n_; }  ///< dropped AO samples at each line start
  int frame_settle_samples() const { return frame_settle_n_; }
  /// AO samples of one pass of one line: settle + out_width.
  std::size_t line_samples() const;
  /// Blocks of whole lines (every line pass of those lines): frame_repeat x blocks per frame.
  int lines_per_block() const { return lines_per_block_; }
  int blocks() const;  ///< for one frame pass; block b covers lines [b, b+1) x lines_per_block
  int block_first_line(int block) const { return block * lines_per_block_; }
  int block_lines(int block) const;               ///< output lines in block `block`
  std::size_t block_ao_samples(int block) const;  ///< includes frame settle in block 0
  std::size_t frame_ao_samples() const;           ///< one frame pass
  std::size_t total_ao_samples() const;           ///< every frame pass (x frame_repeat)
  double frame_time_ns() const;                   ///< every frame pass, settles included
  /// Whether pass `repeat` of output line `line` runs right to left: with serpentine, every
  /// other line pass (counted through the frame pass, repeats included), so the beam never
  /// flies back across the field between two passes.
  bool reversed(int line, int repeat) const {
    return s_.serpentine && (static_cast<long long>(line) * s_.line_repeat + repeat) % 2 == 1;
  }
  /// X/Y volts of block `block`, interleaved x0 y0 x1 y1 ...; size 2 x block_ao_samples(block).
  void waveform(int block, std::span<float> xy_v) const;
  /// Where the beam waits between frames (the first point of the frame, and of its settle).
  std::array<float, 2> park_v() const;
  /// The nominal beam position of an AO sample in field fractions (-1..1 across the full field),
  /// for tests and the simulator: the inverse of the voltage mapping.
  std::array<double, 2> volts_to_field(float x_v, float y_v) const;
  /// X/Y volts of output pixel (col, line): bit for bit the sample waveform() writes there
  /// (col < 0 or >= out_width: a run-up settle point).
  std::array<float, 2> pixel_v(int col, int line) const;
  /// The column of the first AO sample of pass `repeat` of line `line` (settle included).
  int first_col(int line, int repeat) const;
  /// The lowest and highest volts of every sample of the waveform, per axis (x, y): what
  /// make() compared with the safe range.
  std::array<SafeRange, 2> extent_v() const;

 private:
  /// Volts of (col, line) = line base + col x col step, in float: monotone in col and in line,
  /// so the extremes of the waveform are its four corner pixels, exactly.
  std::array<float, 2> line_base_v(int line) const;
  ScanSettings s_;
  FieldVolts field_;
  int out_w_ = 0, out_h_ = 0, settle_n_ = 0, frame_settle_n_ = 0, lines_per_block_ = 1;
  double ao_period_ns_ = 0;
  // Affine map of (col, line) to volts: v = v00 + col * d_col + line * d_line, per axis.
  std::array<double, 2> v00_{}, d_line_{};
  std::array<float, 2> d_col_{};
};

/// Reduces detector samples to pixels: drops settle samples, averages oversampled values, line
/// repeats and frame repeats, maps volts to grey (ScanSettings offset/gain, 8/16 bit). It keeps
/// a pointer to the plan, which must outlive it. Throws std::invalid_argument on an AI range
/// that is not finite with min < max.
class PixelReducer {
 public:
  PixelReducer(const ScanPlan& plan, double ai_min_v, double ai_max_v);
  /// Starts a frame (clears the accumulator).
  void begin_frame();
  /// Adds block `block` of frame pass `pass`: ai_v holds block_ao_samples(block) x ai_per_ao
  /// values of one detector channel, in the order they were sampled. Each block's passes come
  /// in order (0, 1, ...); throws std::invalid_argument on a wrong size, a pass or block out of
  /// range, or a pass out of order.
  void accumulate(int pass, int block, std::span<const float> ai_v);
  /// The averaged frame, CV_8UC1 or CV_16UC1, out_height x out_width. Lines not scanned yet
  /// are 0; a line scanned by fewer frame passes than frame_repeat is their average.
  cv::Mat finish() const;
  /// Lines complete so far (for streaming a frame out block by block): the leading output
  /// lines whose every frame pass has been accumulated.
  int lines_done() const { return lines_done_; }

 private:
  const ScanPlan* plan_;
  double ai_min_v_, ai_max_v_;
  cv::Mat acc_;  // CV_32F sums
  int lines_done_ = 0;
  std::vector<int> passes_;  // frame passes accumulated, per block
};

}  // namespace semservo::scan

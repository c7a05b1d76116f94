#pragma once
/// The device-free half of the comedi DAQ (comedi_daq.hpp): what the board can do, read once at
/// open() into plain structs, and everything decided from it without a handle: the tightest range
/// for a wanted span, the synchronised AI/AO command pair, period quantisation and the period
/// probing, buffer planning, raw <-> volts, timeouts. The practice follows Odemis' semcomedi
/// driver (NI PCI-6251 / PCIe-6361 on FEI and Zeiss SEMs): AI is started by an internal trigger,
/// AO by the AI start (NI "AI START1", TRIG_EXT 18), so both run off one start.
///
/// Nothing here includes <comedilib.h>; the constants below carry comedi's values (checked
/// against comedi.h where the device code includes it).
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "semservo/core/error.hpp"
#include "semservo/hw/streaming_daq.hpp"

namespace semservo::hw {

/// comedi's trigger sources, analog references and subdevice flags (comedi.h values).
namespace comedi_const {
inline constexpr unsigned trig_none = 0x01, trig_now = 0x02, trig_follow = 0x04, trig_timer = 0x10,
                          trig_count = 0x20, trig_ext = 0x40, trig_int = 0x80;
inline constexpr unsigned aref_ground = 0x00, aref_diff = 0x02;
inline constexpr unsigned cmdf_write = 0x40;
inline constexpr unsigned sdf_soft_calibrated = 0x2000, sdf_lsampl = 0x10000000;
/// NI boards: the AO start source that is the AI START1 pulse (Odemis' TRIG_EXT arg 18).
inline constexpr unsigned ni_ai_start1 = 18;
/// Odemis' cap on one command's sample memory.
inline constexpr std::size_t max_command_bytes = std::size_t{64} << 20;
/// Longest AI-per-AO oversampling accepted (Odemis' limit).
inline constexpr int max_oversampling = 1 << 24;
}  // namespace comedi_const

/// The fields of a comedi_cmd, without the data pointer; chanlist holds CR_PACK'ed values.
struct ComediCmd {
  unsigned subdev = 0, flags = 0;
  unsigned start_src = 0, start_arg = 0;
  unsigned scan_begin_src = 0, scan_begin_arg = 0;
  unsigned convert_src = 0, convert_arg = 0;
  unsigned scan_end_src = 0, scan_end_arg = 0;
  unsigned stop_src = 0, stop_arg = 0;
  std::vector<unsigned> chanlist;
  bool operator==(const ComediCmd&) const = default;
};

/// comedi's CR_PACK(chan, range, aref).
constexpr unsigned comedi_cr_pack(unsigned chan, unsigned range, unsigned aref) {
  return ((aref & 0x3u) << 24) | ((range & 0xffu) << 16) | (chan & 0xffffu);
}

/// A comedi polynomial (comedi_polynomial_t): y = sum c_i (x - origin)^i, i <= order.
struct ComediPolynomial {
  double coefficients[4] = {0, 0, 0, 0};
  double expansion_origin = 0;
  unsigned order = 0;
  double operator()(double x) const;
};

/// One subdevice (AO or AI) as read at open().
struct ComediSubdevice {
  int index = -1;  ///< -1: the board has none
  int n_channels = 0;
  std::uint32_t maxdata = 0;
  unsigned flags = 0;  ///< SDF_* (SDF_LSAMPL: 32-bit samples)
  /// Indexed by comedi range index; a range not in volts is {NaN, NaN}.
  std::vector<AnalogRangeV> ranges;
  std::size_t buffer_bytes = 0;  ///< comedi_get_buffer_size
  std::size_t sample_bytes() const { return (flags & comedi_const::sdf_lsampl) ? 4 : 2; }
};

/// The board as read at open(): enough to plan a stream without the device.
struct ComediBoard {
  std::string path, driver, board_name;
  ComediSubdevice ao, ai;
  /// Fastest scan period, index = number of channels in the scan (index 0 unused); 0: untimed.
  std::vector<double> min_ai_period_ns, min_ao_period_ns;
  double max_ao_period_ns = 0;
  double period_quantum_ns = 1;
  std::size_t max_command_scans = 0;  ///< longest stop count the AI subdevice accepts
  /// comedi_test: AO never reaches AI and AI starts only with TRIG_NOW (Odemis' special case).
  bool is_comedi_test() const { return driver == "comedi_test"; }
  std::string label() const;  ///< "comedi ni_pcimio (pci-6251) on /dev/comedi0"
};

/// Picks the range whose span is smallest among those covering [want.min_v, want.max_v]; the
/// error names the wanted span and the widest the device has.
core::Result<int> choose_comedi_range(const std::vector<AnalogRangeV>& ranges, AnalogRangeV want,
                                      const std::string& what);

/// comedi_get_cmd_generic_timed for one subdevice: the command it proposes for `nchan` channels
/// at `period_ns`, or nullopt when the subdevice cannot run timed commands.
using ComediGenericTimed =
    std::function<std::optional<ComediCmd>(unsigned nchan, unsigned period_ns)>;

/// The period the subdevice will actually run for a request: scan_begin_arg of a timed scan, or
/// convert_arg x nchan for a TRIG_FOLLOW scan of timed conversions. Because the proposal is
/// computed from the request only, the rounded period is asked again (up to `retries` times)
/// until it stays put. Fails naming `what` when the subdevice has no timed command.
core::Result<unsigned> probe_comedi_period(const ComediGenericTimed& timed, unsigned nchan,
                                           unsigned period_ns, const std::string& what,
                                           int retries = 2);
/// The fastest period: a 1 ns request, rounded up by the device (Odemis' probe).
core::Result<unsigned> probe_comedi_min_period(const ComediGenericTimed& timed, unsigned nchan,
                                               const std::string& what);
/// The longest period: 2^32 - 1 - min (asking for 2^32 - 1 itself overflows in the drivers).
core::Result<unsigned> probe_comedi_max_period(const ComediGenericTimed& timed, unsigned nchan,
                                               const std::string& what);
/// The timer tick: the step from the fastest period to the next accepted one, found by
/// bisecting the smallest request that leaves the fastest period (monotone rounding assumed).
core::Result<unsigned> probe_comedi_period_quantum(const ComediGenericTimed& timed, unsigned nchan,
                                                   const std::string& what);

/// The longest command in scans: what the device leaves of a 0xFFFFFFFF stop count (its answer
/// `device_max_scans`), capped so one command's samples stay within 64 MiB.
std::size_t comedi_command_scan_cap(std::size_t device_max_scans, std::size_t bytes_per_scan);

/// Buffer use for one stream (all counts in values = samples of one channel each).
struct ComediBufferPlan {
  std::size_t preload_ao_values = 0;   ///< written before the start: the AO buffer, whole scans
  std::size_t write_chunk_values = 0;  ///< one write() of the writer: half the AO buffer
  std::size_t read_chunk_values = 0;   ///< one read(): half the AI buffer, <= 64 MiB
};
core::Result<ComediBufferPlan> plan_comedi_buffers(const ComediBoard& board, std::size_t n_ao,
                                                   std::size_t n_ai);

/// The stream as the device will run it.
struct ComediStreamPlan {
  DaqStreamConfig config;  ///< periods rounded to what the device runs
  double ai_period_ns = 0;
  int ao_range_index = -1, ai_range_index = -1;
  ComediCmd ai_cmd;
  std::optional<ComediCmd> ao_cmd;  ///< none on comedi_test (its AO never reaches AI)
  ComediBufferPlan buffers;
  /// The shortest AO period (dwell) possible at this oversampling and channel count.
  double shortest_ao_period_ns = 0;
};

/// The shortest dwell the board allows with `n_ao` outputs, `n_ai` inputs and `ai_per_ao`
/// oversampling: ai_per_ao x an AI period that is a whole quantum, at least the AI minimum and
/// long enough that the AO minimum holds. Fails when the board has no timed AI for n_ai.
core::Result<double> comedi_shortest_ao_period_ns(const ComediBoard& board, std::size_t n_ao,
                                                  std::size_t n_ai, int ai_per_ao);

/// Checks `want` against the board and builds the command pair. The AI period is ao_period /
/// ai_per_ao rounded to the nearest quantum; the AO period is ai_per_ao times it. Refuses, with
/// the limit named, channels the board lacks, ranges it cannot cover, an oversampling beyond
/// 2^24, a dwell shorter than the shortest possible (named) or longer than the AO timer allows,
/// and a finite stream longer than one command can hold.
core::Result<ComediStreamPlan> plan_comedi_stream(const ComediBoard& board,
                                                  const DaqStreamConfig& want);

/// AI command: TRIG_INT start (TRIG_NOW on comedi_test), scans every ai_period, AREF_DIFF
/// chanlist, stop after ao_samples x ai_per_ao scans (TRIG_NONE when the stream is open-ended).
ComediCmd make_comedi_ai_cmd(const ComediBoard& board, const DaqStreamConfig& cfg, int range_index,
                             unsigned ai_period_ns);
/// AO command: started by TRIG_EXT 18 (the AI start), a scan every ao_period, AREF_GROUND
/// chanlist, stop after ao_samples (TRIG_NONE when open-ended), CMDF_WRITE.
ComediCmd make_comedi_ao_cmd(const ComediBoard& board, const DaqStreamConfig& cfg, int range_index,
                             unsigned ao_period_ns);

/// Names the fields command_test changed, e.g. "scan_begin_arg 1000 -> 1050".
std::string describe_comedi_cmd_change(const ComediCmd& before, const ComediCmd& after);

/// raw <-> volts for one channel at one range: linear over [min, max] and 0..maxdata (comedi's
/// comedi_to_phys), or a calibration polynomial from the board's calibration file (softcal).
class ComediConverter {
 public:
  ComediConverter() = default;
  ComediConverter(AnalogRangeV range, std::uint32_t maxdata) : range_(range), maxdata_(maxdata) {}
  /// Use calibration polynomials; either may be absent (then the linear form is used that way).
  void set_calibration(std::optional<ComediPolynomial> to_volts,
                       std::optional<ComediPolynomial> from_volts);
  double to_volts(std::uint32_t raw) const;
  /// Rounded to the nearest code and clamped to 0..maxdata.
  std::uint32_t from_volts(double v) const;
  bool calibrated() const { return to_volts_poly_.has_value() || from_volts_poly_.has_value(); }

 private:
  AnalogRangeV range_{};
  std::uint32_t maxdata_ = 0;
  std::optional<ComediPolynomial> to_volts_poly_, from_volts_poly_;
};

/// Interleaved volts -> raw samples of `sample_bytes` (2: sampl_t, 4: lsampl_t, native order),
/// one converter per channel of a scan. out.size() must be volts.size() x sample_bytes.
void encode_comedi_samples(std::span<const float> volts,
                           const std::vector<ComediConverter>& per_channel,
                           std::size_t sample_bytes, std::span<std::byte> out);
/// Raw samples -> interleaved volts; in.size() must be out.size() x sample_bytes.
void decode_comedi_samples(std::span<const std::byte> in,
                           const std::vector<ComediConverter>& per_channel,
                           std::size_t sample_bytes, std::span<float> out);

/// Odemis' timeout for a transfer expected to last `expected_ns`: 1.1 x expected + 0.1 s.
std::chrono::milliseconds comedi_timeout(double expected_ns);

}  // namespace semservo::hw

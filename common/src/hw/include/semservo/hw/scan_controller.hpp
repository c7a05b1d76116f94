#pragma once
/// The SEM scan generator role (what DISS5 does for the thesis): scan settings and acquisition.
#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

#include "semservo/core/error.hpp"
#include "semservo/core/frame.hpp"

namespace semservo::hw {

/// One SEM parameter: name (shared by protocol, CLI and config), unit and allowed values.
struct ParamSpec {
  std::string name;
  std::string unit;
  double min = 0;
  double max = 0;
  bool integer = false;
  std::vector<double> allowed;  ///< non-empty: only these values (e.g. apertures)
  std::string description;
};

/// The parameter names every backend accepts, with their default limits.
const std::vector<ParamSpec>& scan_param_specs();
/// Finds a spec by name; nullptr when unknown.
const ParamSpec* find_param_spec(std::string_view name);
/// Checks a value against a spec; the error names the parameter, the value and the range.
core::Status validate_param(const ParamSpec& spec, double value);

/// Thread safety: implementations must allow set/get from one thread while another acquires.
class ScanController {
 public:
  virtual ~ScanController() = default;
  virtual std::string name() const = 0;
  /// Current value of a parameter; not_found for an unknown name.
  virtual core::Result<double> get(std::string_view name) const = 0;
  /// Validates then applies; a refused value leaves every setting unchanged.
  virtual core::Status set(std::string_view name, double value) = 0;
  /// Scans one frame with the settings in force when the scan starts.
  virtual core::Result<core::FramePtr> acquire() = 0;
  /// Incremented each time a set takes effect.
  virtual std::uint64_t settings_generation() const = 0;
  /// Sequence number the next acquired frame will carry.
  virtual std::uint64_t next_sequence() const = 0;
};

}  // namespace semservo::hw

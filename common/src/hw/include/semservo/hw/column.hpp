#pragma once
/// The SEM column set over the vendor's remote protocol (Zeiss RemCon32 first,
/// remcon_column.hpp): the semservo parameters the column owns (magnification, wd_mm, beam_kv,
/// probe_current_pa, stigmator_x/y, brightness, contrast, scan_rotation_deg, blanking,
/// aperture_um, ...), in semservo's names and units (hw::scan_param_specs()).
#include <string>
#include <string_view>
#include <vector>

#include "semservo/core/error.hpp"

namespace semservo::hw {

/// Thread safety: none; one owner (the image server's external-scan backend) drives a column.
class Column {
 public:
  virtual ~Column() = default;
  /// e.g. "RemCon32 on /dev/ttyS0"; every error message starts with it.
  virtual std::string name() const = 0;
  /// Opens the link and checks the microscope answers (RemCon32: VER? names SmartSEM).
  virtual core::Status connect() = 0;
  virtual void disconnect() = 0;
  virtual bool connected() const = 0;
  /// The semservo parameter names this column sets and reads.
  virtual std::vector<std::string> params() const = 0;
  /// Reads a parameter from the microscope (reconnecting once if the line dropped).
  virtual core::Result<double> get(std::string_view name) = 0;
  /// Sets a parameter and waits until the column reports it done (busy polling); an unknown
  /// name is not_found, a refused value names the protocol's error code and meaning.
  virtual core::Status set(std::string_view name, double value) = 0;
};

/// What a fake microscope acts on (the simulated World implements it, sim/plants.hpp): the
/// column's parameters in semservo names and units. Thread safety: implementations must be
/// thread-safe (the fake calls from its serial thread while the simulator scans).
class ColumnPlant {
 public:
  virtual ~ColumnPlant() = default;
  virtual core::Result<double> get(std::string_view name) const = 0;
  virtual core::Status set(std::string_view name, double value) = 0;
};

}  // namespace semservo::hw

#pragma once
/// The shared TOML configuration of both daemons and the CLI, read once through one key schema
/// (semservo/config/schema.hpp: table, name, type, unit, range, default, doc). An unknown table
/// or key is an error naming the nearest valid one, a value of the wrong type or out of range an
/// error naming key, value and range, so a typo never silently falls back to a default. Relative
/// paths in a file are resolved against the file's folder. The reference of every key,
/// docs/configuration.md, is generated from the schema (tests/unit/config keeps it in step).
#include <array>
#include <cstdint>
#include <limits>
#include <map>
#include <string>
#include <string_view>
#include <variant>

#include "semservo/core/error.hpp"
#include "semservo/hw/nv40_serial_stage.hpp"

namespace semservo::config {

/// One number per stage axis (x, y, z).
using Axes = std::array<double, 3>;
/// A task parameter default as written in the file ([tasks.NAME]).
using TaskValue = std::variant<double, std::int64_t, bool, std::string>;

/// Every table and key of the configuration, each member at its built-in default. The schema
/// binds each key to one member, so these initialisers are the defaults it documents and prints.
struct Config {
  std::string source;  ///< path of the file read, empty for built-in defaults

  /// The keys both daemons' tables have: where they listen and how their sessions behave.
  struct Daemon {
    std::string listen;
    std::int64_t queue_depth = 4;
    std::int64_t max_message_mib = 64;
    std::int64_t heartbeat_ms = 1000;
    std::int64_t idle_timeout_ms = 10000;
    std::int64_t shutdown_deadline_ms = 2000;
    std::string log_level = "info";
    std::string port_file;
  };

  struct ImageServer : Daemon {
    ImageServer() { listen = "127.0.0.1:7001"; }
    std::string backend = "sim";
    bool real_time = true;
    std::int64_t bit_depth = 8;
    std::int64_t seed = 1;
    std::string scan_mode = "continuous";
  } image_server;

  struct ControlServer : Daemon {
    ControlServer() { listen = "127.0.0.1:7002"; }
    std::string image_server = "127.0.0.1:7001";
    std::int64_t backoff_initial_ms = 100;
    std::int64_t backoff_max_ms = 5000;
    std::int64_t connect_timeout_ms = 2000;
    std::int64_t request_timeout_ms = 5000;
  } control_server;

  struct Auth {
    std::string credentials;  ///< key file of accepted clients; empty = no authentication
    std::string key_file;     ///< a daemon's own key toward its upstream server
    std::string key_id;
    std::int64_t max_failures = 5;
    double lockout_s = 10;
  } auth;

  struct Tls {
    std::string cert_file;  ///< a daemon's certificate chain (PEM); with key_file: listen with TLS
    std::string key_file;   ///< its private key; must not be group/world readable
    std::string ca_file;    ///< CA (or pinned server certificate) for the daemon's outgoing link
    std::string server_name;  ///< name the upstream certificate must carry; empty = its host
  } tls;

  struct Client {
    std::string server = "127.0.0.1:7002";
    std::string key_file;
    std::string key_id;
    std::string tls_ca_file;      ///< non-empty: connect with TLS, verifying against this file
    std::string tls_server_name;  ///< empty: the host of `server`
  } client;

  struct Runs {
    std::string dir = "runs";
  } runs;

  struct Dashboard {
    std::string listen = "127.0.0.1:7003";  ///< empty = no dashboard (--dashboard overrides)
    std::string web_root;                   ///< empty = the build's copy
  } dashboard;

  struct Quality {
    double min_structure_sigma = 5;  ///< frames must hold structure (tasks::QualityCriteria)
    double min_snr_db = -std::numeric_limits<double>::infinity();    ///< optional SNR floor
    double max_jitter_px = std::numeric_limits<double>::infinity();  ///< optional jitter ceiling
  } quality;

  struct Devices {
    std::string stage = "none";  ///< "none", "nv40" (serial, stage_port)
    std::string stage_port;
    /// The stage's installation limits per axis (x, y, z), inside the NV 40/3's range: the
    /// driver clamps every command to them and no task or client can widen them. stage_min_um /
    /// stage_max_um (um from the range's low end) narrow stage_min_v / stage_max_v when loaded.
    Axes stage_min_v{hw::kNv40OutputRange.min_v, hw::kNv40OutputRange.min_v,
                     hw::kNv40OutputRange.min_v};
    Axes stage_max_v{hw::kNv40OutputRange.max_v, hw::kNv40OutputRange.max_v,
                     hw::kNv40OutputRange.max_v};
    Axes stage_min_um{0, 0, 0};
    Axes stage_max_um{kTravelUm, kTravelUm, kTravelUm};
    Axes stage_max_step_v{hw::kNv40OutputRange.max_step_v, hw::kNv40OutputRange.max_step_v,
                          hw::kNv40OutputRange.max_step_v};
    std::string gripper = "none";  ///< "none", "fake", "serial-daq" (gripper_port)
    std::string gripper_port;
    std::string manipulator = "none";  ///< "none", "mm3a" (serial, manipulator_port)
    std::string manipulator_port;

    static constexpr double kTravelUm =
        (hw::kNv40OutputRange.max_v - hw::kNv40OutputRange.min_v) * hw::kNv40UmPerV;
  } devices;

  /// [external_scan]: the external-scan backend (docs/instruments.md): the DAQ that plays the
  /// scan, the column driver, wiring, safe limits and timing.
  struct ExternalScan {
    std::string daq = "sim";       ///< "sim" or "comedi:/dev/comediN" (--daq)
    std::string column = "none";   ///< "none", "remcon:/dev/ttyS0", "remcon-tcp:HOST:PORT"
    std::string calibration_file;  ///< field volts per magnification; empty = +-4.85 V
    double field_width_um_at_mag1 = 212.3 * 512;
    std::int64_t ao_x_channel = 0, ao_y_channel = 1, ai_se_channel = 0;
    double ao_min_v = -10, ao_max_v = 10, ai_min_v = -10, ai_max_v = 10;
    double safe_min_v = -10, safe_max_v = 10;  ///< both scan inputs
    double video_min_v = 0, video_max_v = 0;   ///< detector video range; equal = the AI range
    double settle_us = 0, frame_settle_us = 0;
    bool settle_run_up = false;  ///< the settle runs up to the line start instead of holding
    std::int64_t oversampling = 1;
    bool serpentine = false;
    double focus_curve_z0_mm = 10;
    std::int64_t io_timeout_ms = 2000;
  } external_scan;

  /// [scan]: initial SEM parameters (hw::scan_param_specs names), validated by the backend.
  std::map<std::string, double> scan;
  /// [tasks.NAME]: default parameters of task NAME, checked by the task runner.
  std::map<std::string, std::map<std::string, TaskValue>> task_defaults;
  /// [sim]: the simulated world, as written (TOML text); checked by the sim backend.
  std::string sim_toml;

  /// Where each key set away from its default came from ("table.key" -> file path or flag), so
  /// an error found later (an endpoint, a key file) names the file or the flag.
  std::map<std::string, std::string> origin;
  /// The origin of table.key: the file or flag that set it, else "default".
  std::string origin_of(std::string_view table, std::string_view key) const;
  /// What an error about table.key's value starts with: "FILE: [table] key" or the flag.
  std::string where(std::string_view table, std::string_view key) const;
};

/// Reads and validates a config file over the defaults.
core::Result<Config> load_config(const std::string& path);
/// The defaults, or the file when `path` is not empty.
core::Result<Config> load_config_or_defaults(const std::string& path);

/// Sets table.key from command-line text (`origin` names the flag in errors and in
/// print_config), parsed and checked as in a file; paths stay relative to the working folder.
core::Status set_value(Config& c, std::string_view table, std::string_view key,
                       std::string_view text, std::string_view origin);

/// Sets one [scan] parameter from "NAME=NUMBER" (--set); the backend checks the name and value.
core::Status set_scan_value(Config& c, const std::string& name_eq_value);

/// The effective configuration as TOML: every key with its unit, range and doc as a comment, and
/// where a value came from when it is not the default. Loading it gives the same configuration.
std::string print_config(const Config& c);

/// The configuration reference in Markdown (docs/configuration.md), generated from the schema.
std::string reference_markdown();

}  // namespace semservo::config

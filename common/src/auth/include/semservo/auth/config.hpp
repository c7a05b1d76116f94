#pragma once
/// The parts of the shared TOML configuration that authentication, the task runner, the
/// dashboard, the devices and the CLI read. The daemons' own tables ([image_server],
/// [control_server]) are read by the daemons and ignored here; other unknown tables or keys are
/// errors naming them, so a typo never silently falls back to a default. Relative paths are
/// resolved against the file's folder.
///
///   [auth]       credentials (accepted keys), key_file + key_id (a daemon's own key for its
///                outgoing link), max_failures, lockout_s
///   [tls]        cert_file + key_file (a daemon listens with TLS only), ca_file + server_name
///                (the control server's link to the image server uses TLS)
///   [client]     server, key_file, key_id, tls_ca_file, tls_server_name  (the CLI and the Python
///   client) [runs]       dir [dashboard]  listen ("" disables), web_root [devices]    stage
///   ("none", "nv40") + stage_port (NV 40/3 serial device), the stage's
///                installation limits per axis (stage_min_v, stage_max_v, stage_min_um,
///                stage_max_um, stage_max_step_v), gripper ("none", "fake"), manipulator
///                ("none", "mm3a") + manipulator_port
///   [quality]    min_structure_sigma, min_snr_db (the tasks' default quality gate,
///                tasks::QualityCriteria; tasks with a min_snr_db parameter add theirs)
///   [tasks.NAME] default parameters of task NAME (numbers, integers, booleans, strings)
#include <array>
#include <cstdint>
#include <limits>
#include <map>
#include <string>
#include <variant>

#include "semservo/core/error.hpp"
#include "semservo/hw/nv40_serial_stage.hpp"

namespace semservo::auth {

/// A task parameter default as written in the file.
using ConfigValue = std::variant<double, std::int64_t, bool, std::string>;

struct Config {
  std::string source;  ///< path of the file read, empty for built-in defaults

  struct Auth {
    std::string credentials;  ///< key file of accepted clients; empty = no authentication
    std::string key_file;     ///< a daemon's own key toward its upstream server
    std::string key_id;
    int max_failures = 5;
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
    double min_snr_db =
        -std::numeric_limits<double>::infinity();  ///< optional SNR floor; none by default
  } quality;

  struct Devices {
    std::string stage = "none";  ///< "none", "nv40" (serial, stage_port)
    std::string stage_port;
    /// The stage's installation limits per axis (x, y, z), inside the NV 40/3's range: the
    /// driver clamps every command to them and no task or client can widen them. Read from
    /// stage_min_v / stage_max_v (V) and stage_min_um / stage_max_um (um from the range's low
    /// end), the narrower of the two winning, and stage_max_step_v; each key takes one number
    /// for every axis or an array of three.
    std::array<double, 3> stage_min_v{hw::kNv40OutputRange.min_v, hw::kNv40OutputRange.min_v,
                                      hw::kNv40OutputRange.min_v};
    std::array<double, 3> stage_max_v{hw::kNv40OutputRange.max_v, hw::kNv40OutputRange.max_v,
                                      hw::kNv40OutputRange.max_v};
    std::array<double, 3> stage_max_step_v{hw::kNv40OutputRange.max_step_v,
                                           hw::kNv40OutputRange.max_step_v,
                                           hw::kNv40OutputRange.max_step_v};
    std::string gripper = "none";
    std::string manipulator = "none";  ///< "none", "mm3a" (serial, manipulator_port)
    std::string manipulator_port;
  } devices;

  std::map<std::string, std::map<std::string, ConfigValue>> task_defaults;
};

/// Reads and validates a config file.
core::Result<Config> load_config(const std::string& path);

}  // namespace semservo::auth

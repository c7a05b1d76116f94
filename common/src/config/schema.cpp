#include "semservo/config/schema.hpp"

#include <algorithm>

#include <fmt/format.h>

namespace semservo::config {

namespace {

/// The member `m` of Config as a Field.
#define SEMSERVO_FIELD(m) +[](Config& c) -> auto& { return c.m; }

constexpr double kMinV = hw::kNv40OutputRange.min_v;
constexpr double kMaxV = hw::kNv40OutputRange.max_v;
constexpr double kTravelUm = Config::Devices::kTravelUm;
constexpr double kInt64Max = 9.2e18;

/// The member `M` of the table member `T` of Config, as a Field.
template <auto T, auto M>
auto& at(Config& c) {
  return (c.*T).*M;
}

/// The keys both daemons' tables have (Config::Daemon), for the table `T` named `table`.
template <auto T>
std::vector<Key> daemon_keys(std::string_view table) {
  using D = Config::Daemon;
  return {
      {.table = table,
       .name = "listen",
       .type = Type::endpoint,
       .field = &at<T, &D::listen>,
       .unit = "HOST:PORT",
       .doc = "address to listen on; port 0 = ephemeral (--listen)"},
      {.table = table,
       .name = "queue_depth",
       .type = Type::integer,
       .field = &at<T, &D::queue_depth>,
       .unit = "frames",
       .min = 1,
       .max = 1024,
       .doc = "frames queued per subscriber before the oldest is dropped (--queue-depth)"},
      {.table = table,
       .name = "max_message_mib",
       .type = Type::integer,
       .field = &at<T, &D::max_message_mib>,
       .unit = "MiB",
       .min = 1,
       .max = 4096,
       .doc = "largest message accepted or sent (--max-message-mib)"},
      {.table = table,
       .name = "heartbeat_ms",
       .type = Type::integer,
       .field = &at<T, &D::heartbeat_ms>,
       .unit = "ms",
       .min = 0,
       .max = kInt64Max,
       .doc = "a heartbeat is sent when nothing else was sent for this long"},
      {.table = table,
       .name = "idle_timeout_ms",
       .type = Type::integer,
       .field = &at<T, &D::idle_timeout_ms>,
       .unit = "ms",
       .min = 0,
       .max = kInt64Max,
       .doc = "close a session that sent nothing for this long; 0 = never"},
      {.table = table,
       .name = "shutdown_deadline_ms",
       .type = Type::integer,
       .field = &at<T, &D::shutdown_deadline_ms>,
       .unit = "ms",
       .min = 0,
       .max = kInt64Max,
       .doc = "SIGINT/SIGTERM: stop accepting, flush writes this long, then close"},
      {.table = table,
       .name = "log_level",
       .type = Type::text,
       .field = &at<T, &D::log_level>,
       .doc = "trace, debug, info, warn or error (--log-level)"},
      {.table = table,
       .name = "port_file",
       .type = Type::text,
       .field = &at<T, &D::port_file>,
       .doc = "write the bound port to this file; empty = none (--port-file)"},
  };
}

std::vector<Key> image_server_keys() {
  auto keys = daemon_keys<&Config::image_server>("image_server");
  keys.insert(
      keys.begin() + 1,
      {
          {.table = "image_server",
           .name = "backend",
           .type = Type::choice,
           .field = SEMSERVO_FIELD(image_server.backend),
           .choices = {"sim", "synthetic", "external-scan"},
           .doc = "scan backend: the simulated SEM with ground truth, synthetic frames, or "
                  "semservo's own scan through a DAQ ([external_scan]) (--backend)"},
          {.table = "image_server",
           .name = "real_time",
           .type = Type::boolean,
           .field = SEMSERVO_FIELD(image_server.real_time),
           .doc = "pace scans by dwell x pixels; false: virtual clock, frames as fast as they "
                  "render (--virtual-time)"},
          {.table = "image_server",
           .name = "bit_depth",
           .type = Type::integer,
           .field = SEMSERVO_FIELD(image_server.bit_depth),
           .unit = "bit",
           .choices = {"8", "16"},
           .doc = "frame bit depth (--bit-depth)"},
          {.table = "image_server",
           .name = "seed",
           .type = Type::integer,
           .field = SEMSERVO_FIELD(image_server.seed),
           .min = -kInt64Max,
           .max = kInt64Max,
           .doc = "noise seed, for deterministic runs"},
          {.table = "image_server",
           .name = "scan_mode",
           .type = Type::choice,
           .field = SEMSERVO_FIELD(image_server.scan_mode),
           .choices = {"continuous", "single"},
           .doc = "scan continuously, or one scan per grab (--scan-mode)"},
      });
  return keys;
}

std::vector<Key> control_server_keys() {
  auto keys = daemon_keys<&Config::control_server>("control_server");
  keys.insert(keys.begin() + 1,
              {
                  {.table = "control_server",
                   .name = "image_server",
                   .type = Type::endpoint,
                   .field = SEMSERVO_FIELD(control_server.image_server),
                   .unit = "HOST:PORT",
                   .doc = "the image server to link to (--image-server)"},
                  {.table = "control_server",
                   .name = "backoff_initial_ms",
                   .type = Type::integer,
                   .field = SEMSERVO_FIELD(control_server.backoff_initial_ms),
                   .unit = "ms",
                   .min = 0,
                   .max = kInt64Max,
                   .doc = "image link reconnect delay (at least 1 ms), doubled per failure"},
                  {.table = "control_server",
                   .name = "backoff_max_ms",
                   .type = Type::integer,
                   .field = SEMSERVO_FIELD(control_server.backoff_max_ms),
                   .unit = "ms",
                   .min = 0,
                   .max = kInt64Max,
                   .doc = "... up to this (at least 1 ms)"},
                  {.table = "control_server",
                   .name = "connect_timeout_ms",
                   .type = Type::integer,
                   .field = SEMSERVO_FIELD(control_server.connect_timeout_ms),
                   .unit = "ms",
                   .min = 0,
                   .max = kInt64Max,
                   .doc = "give up one connection attempt to the image server after this"},
                  {.table = "control_server",
                   .name = "request_timeout_ms",
                   .type = Type::integer,
                   .field = SEMSERVO_FIELD(control_server.request_timeout_ms),
                   .unit = "ms",
                   .min = 0,
                   .max = kInt64Max,
                   .doc = "a request passed to the image server fails after this"},
              });
  return keys;
}

// Every other table, one entry per key.
const std::vector<Key> kOtherKeys = {
    // [auth]
    {.table = "auth",
     .name = "credentials",
     .type = Type::path,
     .field = SEMSERVO_FIELD(auth.credentials),
     .doc = "key file of the clients this daemon accepts (mode 0600); empty = no authentication"},
    {.table = "auth",
     .name = "key_file",
     .type = Type::path,
     .field = SEMSERVO_FIELD(auth.key_file),
     .doc = "this daemon's own key toward its upstream server (the control server's link)"},
    {.table = "auth",
     .name = "key_id",
     .type = Type::text,
     .field = SEMSERVO_FIELD(auth.key_id),
     .doc = "key id within key_file; empty = its first key"},
    {.table = "auth",
     .name = "max_failures",
     .type = Type::integer,
     .field = SEMSERVO_FIELD(auth.max_failures),
     .min = 1,
     .max = 1000,
     .doc = "failed logins per (address, key id) before a lockout"},
    {.table = "auth",
     .name = "lockout_s",
     .type = Type::number,
     .field = SEMSERVO_FIELD(auth.lockout_s),
     .unit = "s",
     .min = 0,
     .max = 86400,
     .doc = "how long a lockout lasts"},
    // [tls]
    {.table = "tls",
     .name = "cert_file",
     .type = Type::path,
     .field = SEMSERVO_FIELD(tls.cert_file),
     .doc = "certificate chain (PEM); with key_file this daemon listens with TLS only"},
    {.table = "tls",
     .name = "key_file",
     .type = Type::path,
     .field = SEMSERVO_FIELD(tls.key_file),
     .doc = "private key of cert_file (PEM, mode 0600)"},
    {.table = "tls",
     .name = "ca_file",
     .type = Type::path,
     .field = SEMSERVO_FIELD(tls.ca_file),
     .doc = "control server: reach the image server with TLS, trusting this CA or certificate"},
    {.table = "tls",
     .name = "server_name",
     .type = Type::text,
     .field = SEMSERVO_FIELD(tls.server_name),
     .doc = "name the upstream certificate must carry; empty = the host of image_server"},
    // [client]
    {.table = "client",
     .name = "server",
     .type = Type::endpoint,
     .field = SEMSERVO_FIELD(client.server),
     .unit = "HOST:PORT",
     .doc = "the control server the CLI talks to (--server)"},
    {.table = "client",
     .name = "key_file",
     .type = Type::path,
     .field = SEMSERVO_FIELD(client.key_file),
     .doc = "the CLI's key (after --key and $SEMSERVO_KEY_FILE)"},
    {.table = "client",
     .name = "key_id",
     .type = Type::text,
     .field = SEMSERVO_FIELD(client.key_id),
     .doc = "key id within key_file; empty = its first key"},
    {.table = "client",
     .name = "tls_ca_file",
     .type = Type::path,
     .field = SEMSERVO_FIELD(client.tls_ca_file),
     .doc = "connect with TLS, trusting this CA or certificate; empty = plain TCP"},
    {.table = "client",
     .name = "tls_server_name",
     .type = Type::text,
     .field = SEMSERVO_FIELD(client.tls_server_name),
     .doc = "name the server's certificate must carry; empty = the host of server"},
    // [runs]
    {.table = "runs",
     .name = "dir",
     .type = Type::path,
     .field = SEMSERVO_FIELD(runs.dir),
     .doc = "folder of the run directories (the control server writes, the CLI lists)"},
    // [dashboard]
    {.table = "dashboard",
     .name = "listen",
     .type = Type::text,
     .field = SEMSERVO_FIELD(dashboard.listen),
     .unit = "HOST:PORT",
     .doc = "the control server's web dashboard; \"\" = none (--dashboard)"},
    {.table = "dashboard",
     .name = "web_root",
     .type = Type::path,
     .field = SEMSERVO_FIELD(dashboard.web_root),
     .doc = "folder with index.html, app.js, style.css, vendor/; empty = the build's copy"},
    // [quality]
    {.table = "quality",
     .name = "min_structure_sigma",
     .type = Type::number,
     .field = SEMSERVO_FIELD(quality.min_structure_sigma),
     .unit = "grey levels",
     .min = 0,
     .max = 1e6,
     .doc = "the tasks' quality gate: a frame must hold this much structure"},
    {.table = "quality",
     .name = "min_snr_db",
     .type = Type::number,
     .field = SEMSERVO_FIELD(quality.min_snr_db),
     .unit = "dB",
     .min = -100,
     .max = 100,
     .doc = "the gate's SNR floor; -inf = none (tasks with a min_snr_db parameter add theirs)"},
    {.table = "quality",
     .name = "max_jitter_px",
     .type = Type::number,
     .field = SEMSERVO_FIELD(quality.max_jitter_px),
     .unit = "px",
     .min = 0,
     .max = 100,
     .doc = "the gate refuses frames whose RMS scan-line jitter is above this; inf = no limit"},
    // [devices]
    {.table = "devices",
     .name = "stage",
     .type = Type::choice,
     .field = SEMSERVO_FIELD(devices.stage),
     .choices = {"none", "nv40"},
     .doc = "the piezo stage: none, or an NV 40/3 amplifier on stage_port"},
    {.table = "devices",
     .name = "stage_port",
     .type = Type::text,
     .field = SEMSERVO_FIELD(devices.stage_port),
     .doc = "serial device of the NV 40/3"},
    {.table = "devices",
     .name = "stage_min_v",
     .type = Type::axes,
     .field = SEMSERVO_FIELD(devices.stage_min_v),
     .unit = "V",
     .min = kMinV,
     .max = kMaxV,
     .doc = "installation limit: lowest voltage per axis (within the NV 40/3's range)"},
    {.table = "devices",
     .name = "stage_max_v",
     .type = Type::axes,
     .field = SEMSERVO_FIELD(devices.stage_max_v),
     .unit = "V",
     .min = kMinV,
     .max = kMaxV,
     .doc = "installation limit: highest voltage per axis"},
    {.table = "devices",
     .name = "stage_min_um",
     .type = Type::axes,
     .field = SEMSERVO_FIELD(devices.stage_min_um),
     .unit = "um",
     .min = 0,
     .max = kTravelUm,
     .doc = "installation limit in um from the range's low end; narrows stage_min_v"},
    {.table = "devices",
     .name = "stage_max_um",
     .type = Type::axes,
     .field = SEMSERVO_FIELD(devices.stage_max_um),
     .unit = "um",
     .min = 0,
     .max = kTravelUm,
     .doc = "installation limit in um from the range's low end; narrows stage_max_v"},
    {.table = "devices",
     .name = "stage_max_step_v",
     .type = Type::axes,
     .field = SEMSERVO_FIELD(devices.stage_max_step_v),
     .unit = "V",
     .min = 0.001,
     .max = hw::kNv40OutputRange.max_step_v,
     .doc = "largest single voltage step per axis; the driver splits longer moves"},
    {.table = "devices",
     .name = "gripper",
     .type = Type::choice,
     .field = SEMSERVO_FIELD(devices.gripper),
     .choices = {"none", "fake", "serial-daq"},
     .doc = "the gripper: none, a fake one, or an FT-G32 on a DAQ reached over gripper_port "
            "(the simulated SEM's: the image server's --fake-devices \"daq\")"},
    {.table = "devices",
     .name = "gripper_port",
     .type = Type::text,
     .field = SEMSERVO_FIELD(devices.gripper_port),
     .doc = "serial device of the DAQ bridge (gripper = \"serial-daq\")"},
    {.table = "devices",
     .name = "manipulator",
     .type = Type::choice,
     .field = SEMSERVO_FIELD(devices.manipulator),
     .choices = {"none", "mm3a"},
     .doc = "the manipulator: none, or an MM3A on manipulator_port"},
    {.table = "devices",
     .name = "manipulator_port",
     .type = Type::text,
     .field = SEMSERVO_FIELD(devices.manipulator_port),
     .doc = "serial device of the MM3A"},
    // [external_scan]
    {.table = "external_scan",
     .name = "daq",
     .type = Type::text,
     .field = SEMSERVO_FIELD(external_scan.daq),
     .doc =
         "the DAQ that plays the scan: sim (on the simulated SEM) or comedi:/dev/comediN (--daq)"},
    {.table = "external_scan",
     .name = "column",
     .type = Type::text,
     .field = SEMSERVO_FIELD(external_scan.column),
     .doc = "the column driver: none, remcon:/dev/ttyS0 or remcon-tcp:HOST:PORT (--column)"},
    {.table = "external_scan",
     .name = "calibration_file",
     .type = Type::path,
     .field = SEMSERVO_FIELD(external_scan.calibration_file),
     .doc = "field volts per magnification (TOML, docs/instruments.md); empty = +-4.85 V at every "
            "magnification"},
    {.table = "external_scan",
     .name = "field_width_um_at_mag1",
     .type = Type::number,
     .field = SEMSERVO_FIELD(external_scan.field_width_um_at_mag1),
     .unit = "um",
     .min = 1,
     .max = 1000000000.0,
     .doc = "field width at magnification 1: the field at magnification m is this / m wide"},
    {.table = "external_scan",
     .name = "ao_x_channel",
     .type = Type::integer,
     .field = SEMSERVO_FIELD(external_scan.ao_x_channel),
     .unit = "",
     .min = 0,
     .max = 255,
     .doc = "DAQ analog output wired to the X deflection input"},
    {.table = "external_scan",
     .name = "ao_y_channel",
     .type = Type::integer,
     .field = SEMSERVO_FIELD(external_scan.ao_y_channel),
     .unit = "",
     .min = 0,
     .max = 255,
     .doc = "DAQ analog output wired to the Y deflection input"},
    {.table = "external_scan",
     .name = "ai_se_channel",
     .type = Type::integer,
     .field = SEMSERVO_FIELD(external_scan.ai_se_channel),
     .unit = "",
     .min = 0,
     .max = 255,
     .doc = "DAQ analog input wired to the detector video output"},
    {.table = "external_scan",
     .name = "ao_min_v",
     .type = Type::number,
     .field = SEMSERVO_FIELD(external_scan.ao_min_v),
     .unit = "V",
     .min = -20,
     .max = 20,
     .doc = "analog output range programmed on the DAQ: low end"},
    {.table = "external_scan",
     .name = "ao_max_v",
     .type = Type::number,
     .field = SEMSERVO_FIELD(external_scan.ao_max_v),
     .unit = "V",
     .min = -20,
     .max = 20,
     .doc = "... high end"},
    {.table = "external_scan",
     .name = "ai_min_v",
     .type = Type::number,
     .field = SEMSERVO_FIELD(external_scan.ai_min_v),
     .unit = "V",
     .min = -20,
     .max = 20,
     .doc = "analog input range programmed on the DAQ: low end"},
    {.table = "external_scan",
     .name = "ai_max_v",
     .type = Type::number,
     .field = SEMSERVO_FIELD(external_scan.ai_max_v),
     .unit = "V",
     .min = -20,
     .max = 20,
     .doc = "... high end"},
    {.table = "external_scan",
     .name = "safe_min_v",
     .type = Type::number,
     .field = SEMSERVO_FIELD(external_scan.safe_min_v),
     .unit = "V",
     .min = -20,
     .max = 20,
     .doc = "lowest voltage the scan inputs accept: no waveform sample goes below"},
    {.table = "external_scan",
     .name = "safe_max_v",
     .type = Type::number,
     .field = SEMSERVO_FIELD(external_scan.safe_max_v),
     .unit = "V",
     .min = -20,
     .max = 20,
     .doc = "highest voltage the scan inputs accept: no waveform sample goes above"},
    {.table = "external_scan",
     .name = "video_min_v",
     .type = Type::number,
     .field = SEMSERVO_FIELD(external_scan.video_min_v),
     .unit = "V",
     .min = -20,
     .max = 20,
     .doc = "detector video voltage shown black (with video_max_v; equal ends = the AI range)"},
    {.table = "external_scan",
     .name = "video_max_v",
     .type = Type::number,
     .field = SEMSERVO_FIELD(external_scan.video_max_v),
     .unit = "V",
     .min = -20,
     .max = 20,
     .doc = "detector video voltage shown white"},
    {.table = "external_scan",
     .name = "settle_us",
     .type = Type::number,
     .field = SEMSERVO_FIELD(external_scan.settle_us),
     .unit = "us",
     .min = 0,
     .max = 1000000.0,
     .doc = "line settle (flyback): the beam waits this long at each line start (dropped samples)"},
    {.table = "external_scan",
     .name = "frame_settle_us",
     .type = Type::number,
     .field = SEMSERVO_FIELD(external_scan.frame_settle_us),
     .unit = "us",
     .min = 0,
     .max = 10000000.0,
     .doc = "frame settle before the first line of each frame (dropped)"},
    {.table = "external_scan",
     .name = "settle_run_up",
     .type = Type::boolean,
     .field = SEMSERVO_FIELD(external_scan.settle_run_up),
     .doc = "the line settle runs up to the first pixel at line speed instead of holding on it "
            "(less line-start distortion; its points count against the safe range)"},
    {.table = "external_scan",
     .name = "oversampling",
     .type = Type::integer,
     .field = SEMSERVO_FIELD(external_scan.oversampling),
     .unit = "",
     .min = 1,
     .max = 1024,
     .doc = "detector samples per pixel, averaged"},
    {.table = "external_scan",
     .name = "serpentine",
     .type = Type::boolean,
     .field = SEMSERVO_FIELD(external_scan.serpentine),
     .doc = "odd lines right to left (no flyback; lines may misalign)"},
    {.table = "external_scan",
     .name = "focus_curve_z0_mm",
     .type = Type::number,
     .field = SEMSERVO_FIELD(external_scan.focus_curve_z0_mm),
     .unit = "mm",
     .min = 0.001,
     .max = 1000000.0,
     .doc = "curvature of the focus curve that maps focus_step to wd_mm when the column sets only "
            "wd_mm"},
    {.table = "external_scan",
     .name = "io_timeout_ms",
     .type = Type::integer,
     .field = SEMSERVO_FIELD(external_scan.io_timeout_ms),
     .unit = "ms",
     .min = 1,
     .max = 3600000.0,
     .doc = "a DAQ transfer fails this long after its samples should have played"},
};

std::vector<Key> all_keys() {
  std::vector<Key> keys = image_server_keys();
  for (auto&& part : {control_server_keys(), kOtherKeys})
    keys.insert(keys.end(), part.begin(), part.end());
  return keys;
}

const std::vector<Key> kSchema = all_keys();

#undef SEMSERVO_FIELD

const std::vector<OpenTable> kOpenTables = {
    {"scan", "initial SEM parameters NAME = number, validated like set_param (docs/protocol.md)"},
    {"tasks",
     "[tasks.NAME]: default parameters of task NAME, numbers, booleans or strings "
     "(docs/tasks.md)"},
    {"sim", "the simulated world of the sim backend, checked by it (docs/simulator.md)"},
};

}  // namespace

std::span<const Key> schema() { return kSchema; }
std::span<const OpenTable> open_tables() { return kOpenTables; }

const Key* find_key(std::string_view table, std::string_view name) {
  for (const auto& k : kSchema)
    if (k.table == table && k.name == name) return &k;
  return nullptr;
}

std::string range_text(const Key& k) {
  if (!k.choices.empty()) {
    std::string s;
    for (std::size_t i = 0; i < k.choices.size(); ++i) {
      if (i > 0) s += i + 1 == k.choices.size() ? " or " : ", ";
      s += k.type == Type::choice ? fmt::format("\"{}\"", k.choices[i]) : std::string(k.choices[i]);
    }
    return s;
  }
  const bool bounded_below = k.min > -kInt64Max, bounded_above = k.max < kInt64Max;
  if (!bounded_below && !bounded_above) return "";
  const auto bound = [](double b) { return fmt::format("{:g}", b); };
  if (!bounded_above) return fmt::format(">= {}", bound(k.min));
  return fmt::format("[{}, {}]", bound(k.min), bound(k.max));
}

std::vector<std::string_view> key_names(std::string_view table) {
  std::vector<std::string_view> out;
  for (const auto& k : kSchema)
    if (k.table == table) out.push_back(k.name);
  return out;
}

std::vector<std::string_view> table_names() {
  std::vector<std::string_view> out;
  for (const auto& k : kSchema)
    if (out.empty() || out.back() != k.table) out.push_back(k.table);
  for (const auto& t : kOpenTables) out.push_back(t.name);
  return out;
}

std::size_t edit_distance(std::string_view a, std::string_view b) {
  std::vector<std::size_t> row(b.size() + 1);
  for (std::size_t j = 0; j <= b.size(); ++j) row[j] = j;
  for (std::size_t i = 1; i <= a.size(); ++i) {
    std::size_t diag = row[0];
    row[0] = i;
    for (std::size_t j = 1; j <= b.size(); ++j) {
      const std::size_t up = row[j];
      row[j] = std::min({row[j] + 1, row[j - 1] + 1, diag + (a[i - 1] == b[j - 1] ? 0 : 1)});
      diag = up;
    }
  }
  return row[b.size()];
}

std::string_view nearest(std::string_view word, std::span<const std::string_view> candidates) {
  std::string_view best;
  std::size_t best_d = 0;
  for (auto c : candidates) {
    const std::size_t d = edit_distance(word, c);
    if (best.empty() || d < best_d) {
      best = c;
      best_d = d;
    }
  }
  // Further than half the word away is another word, not a typo of this one.
  if (best.empty() || best_d > std::max<std::size_t>(2, word.size() / 2)) return {};
  return best;
}

std::string did_you_mean(std::string_view word, std::span<const std::string_view> candidates) {
  const auto n = nearest(word, candidates);
  return n.empty() ? std::string() : fmt::format(" (did you mean '{}'?)", n);
}

}  // namespace semservo::config

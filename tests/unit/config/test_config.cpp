// The configuration module: the key schema, loading, errors with suggestions, --print-config's
// round trip, the daemons' defaults, and docs/configuration.md against the schema.
#include <sys/stat.h>
#include <unistd.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <set>
#include <sstream>
#include <string>

#include <catch2/catch.hpp>

#include "semservo/config/config.hpp"
#include "semservo/config/schema.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/image_server/image_server.hpp"
#include "semservo_test/temp_dir.hpp"

using namespace semservo;
using namespace semservo::config;
namespace fs = std::filesystem;

namespace {

struct TempDir : test::TempDir {
  TempDir() : test::TempDir("config") {}
};

void write_file(const fs::path& p, const std::string& text) { std::ofstream(p) << text; }

/// The error of loading `text` from DIR/config.toml.
std::string load_error(const TempDir& d, const std::string& text) {
  write_file(d.path / "config.toml", text);
  auto r = load_config((d.path / "config.toml").string());
  REQUIRE_FALSE(r.ok());
  return r.error().message();
}

fs::path source_dir() {
  const char* s = std::getenv("SEMSERVO_SOURCE_DIR");
  return s != nullptr ? fs::path(s) : fs::current_path();
}

std::string read_file(const fs::path& p) {
  std::ifstream f(p);
  std::stringstream ss;
  ss << f.rdbuf();
  return ss.str();
}

}  // namespace

TEST_CASE("config files load, resolve paths and reject typos", "[unit][config]") {
  TempDir d;
  write_file(
      d.path / "c.toml",
      "[control_server]\nlisten = \"0.0.0.0:9002\"\n"
      "[auth]\ncredentials = \"keys.toml\"\nmax_failures = 3\n"
      "[client]\nkey_file = \"/abs/k.toml\"\n[runs]\ndir = \"out/runs\"\n"
      "[devices]\nstage = \"nv40\"\nstage_port = \"/dev/pts/4\"\n"
      "manipulator = \"mm3a\"\nmanipulator_port = \"/dev/pts/5\"\n[quality]\nmin_snr_db = -3.5\n"
      "[tasks.autofocus]\nsteps = 12\nmethod = \"brenner\"\ncoarse = true\n");
  auto c = load_config((d.path / "c.toml").string());
  REQUIRE(c.ok());
  CHECK(c->control_server.listen == "0.0.0.0:9002");
  CHECK(c->auth.credentials == (d.path / "keys.toml").lexically_normal().string());
  CHECK(c->runs.dir == (d.path / "out/runs").lexically_normal().string());
  CHECK(c->client.key_file == "/abs/k.toml");
  CHECK(c->client.server == "127.0.0.1:7002");  // default kept
  CHECK(c->auth.max_failures == 3);
  CHECK(c->devices.stage_port == "/dev/pts/4");
  CHECK(c->devices.manipulator == "mm3a");
  CHECK(c->devices.manipulator_port == "/dev/pts/5");
  CHECK(c->quality.min_snr_db == -3.5);
  CHECK(std::get<std::int64_t>(c->task_defaults["autofocus"]["steps"]) == 12);
  CHECK(std::get<std::string>(c->task_defaults["autofocus"]["method"]) == "brenner");
  CHECK(std::get<bool>(c->task_defaults["autofocus"]["coarse"]));

  auto load = [&](const std::string& text) { return load_error(d, text); };
  CHECK_THAT(load("[auth]\ncredentails = \"x\"\n"),
             Catch::Contains("[auth] unknown key 'credentails' (did you mean 'credentials'?)"));
  CHECK_THAT(load("[auth]\nmax_failures = 0\n"), Catch::Contains("outside"));
  CHECK_THAT(load("[sever]\n"), Catch::Contains("unknown section [sever]"));
  CHECK_THAT(load("[quality]\nmin_snr_db = 500\n"), Catch::Contains("outside"));
  CHECK_THAT(load("[devices]\nstage = \"nv40\"\n"), Catch::Contains("needs stage_port"));
  CHECK_THAT(load("[devices]\nstage = \"laser\"\n"), Catch::Contains("not one of"));
  CHECK_THAT(load("[devices]\nmanipulator = \"mm3a\"\n"),
             Catch::Contains("needs manipulator_port"));
  CHECK_THAT(load("[client\n"), Catch::Contains("line"));
}

TEST_CASE("config: an unknown key names the file, the table and the nearest key",
          "[unit][config]") {
  TempDir d;
  const std::string file = (d.path / "config.toml").string();
  CHECK(load_error(d, "[quality]\nmin_structure_sigm = 4\n") ==
        file +
            ": [quality] unknown key 'min_structure_sigm' (did you mean 'min_structure_sigma'?)");
  CHECK(load_error(d, "[image_server]\nqueue_dpeth = 4\n") ==
        file + ": [image_server] unknown key 'queue_dpeth' (did you mean 'queue_depth'?)");
  CHECK(load_error(d, "[control_sever]\n") ==
        file + ": unknown section [control_sever] (did you mean 'control_server'?)");
  CHECK_THAT(load_error(d, "[scan]\nmagnifcation = 5000\n"),
             Catch::Contains("[scan] magnifcation is not a SEM parameter (did you mean "
                             "'magnification'?)"));
  // Nothing near: no suggestion rather than a wild one.
  CHECK(load_error(d, "[runs]\ncompletely_different = 1\n") ==
        file + ": [runs] unknown key 'completely_different'");
  CHECK(edit_distance("kitten", "sitting") == 3);
  CHECK(edit_distance("", "abc") == 3);
  CHECK(edit_distance("same", "same") == 0);
}

TEST_CASE("config: a value of the wrong type or out of range names key, value and range",
          "[unit][config]") {
  TempDir d;
  const std::string file = (d.path / "config.toml").string();
  CHECK(load_error(d, "[image_server]\nqueue_depth = \"four\"\n") ==
        file + ": [image_server] queue_depth = 'four' must be an integer in [1, 1024]");
  CHECK(load_error(d, "[image_server]\nqueue_depth = 0\n") ==
        file + ": [image_server] queue_depth = 0 is outside [1, 1024] frames");
  CHECK(load_error(d, "[image_server]\nbit_depth = 12\n") ==
        file + ": [image_server] bit_depth = 12 must be one of 8 or 16");
  CHECK(load_error(d, "[image_server]\nreal_time = 1\n") ==
        file + ": [image_server] real_time = 1 must be true or false");
  CHECK(load_error(d, "[image_server]\nscan_mode = \"burst\"\n") ==
        file + ": [image_server] scan_mode = 'burst' is not one of \"continuous\" or \"single\"");
  CHECK(load_error(d, "[control_server]\nheartbeat_ms = -1\n") ==
        file + ": [control_server] heartbeat_ms = -1 is outside >= 0 ms");
  CHECK(load_error(d, "[auth]\nlockout_s = true\n") ==
        file + ": [auth] lockout_s = true must be a number in [0, 86400]");
  CHECK(load_error(d, "[devices]\nstage_max_v = [90, 120, 140]\n") ==
        file + ": [devices] stage_max_v[2] = 140 is outside [-20, 130] V");
  CHECK(load_error(d, "[devices]\nstage_max_v = [90, 120]\n") ==
        file +
            ": [devices] stage_max_v must be one number or an array of 3 (x, y, z), got 2 "
            "values");
  CHECK(load_error(d, "[scan]\ndwell_ns = \"long\"\n") ==
        file + ": [scan] dwell_ns must be a number");
  CHECK(load_error(d, "[tasks]\nautofocus = 3\n") == file + ": [tasks.autofocus] must be a table");
  CHECK(load_error(d, "[tls]\ncert_file = \"a.crt\"\n") ==
        file + ": [tls] cert_file and key_file go together (both or neither)");

  // The same checks for a command-line value, named by its flag.
  Config c;
  CHECK(set_value(c, "image_server", "queue_depth", "2000", "--queue-depth").message() ==
        "--queue-depth: [image_server] queue_depth = 2000 is outside [1, 1024] frames");
  CHECK(set_value(c, "image_server", "real_time", "maybe", "--virtual-time").message() ==
        "--virtual-time: [image_server] real_time = 'maybe' must be true or false");
  REQUIRE_FALSE(set_value(c, "image_server", "listen", "0.0.0.0:9001", "--listen"));
  CHECK(c.image_server.listen == "0.0.0.0:9001");
  CHECK(c.origin_of("image_server", "listen") == "--listen");
  CHECK(c.where("image_server", "listen") == "--listen");
  CHECK_FALSE(set_scan_value(c, "dwell_ns=300"));
  CHECK(c.scan.at("dwell_ns") == 300);
  CHECK(set_scan_value(c, "dwell_ns").message() == "--set dwell_ns: expected NAME=NUMBER");
}

TEST_CASE("config: defaults come from the schema and match the daemons' own", "[unit][config]") {
  const Config c;
  CHECK(value_text(*find_key("image_server", "listen"), c) == "\"127.0.0.1:7001\"");
  CHECK(value_text(*find_key("control_server", "listen"), c) == "\"127.0.0.1:7002\"");
  CHECK(value_text(*find_key("quality", "min_snr_db"), c) == "-inf");
  CHECK(value_text(*find_key("devices", "stage_max_v"), c) == "130.0");
  std::set<std::string> seen;
  for (const auto& k : schema()) {
    INFO(k.table << "." << k.name);
    CHECK(seen.insert(std::string(k.table) + "." + std::string(k.name)).second);  // no twice
    CHECK_FALSE(k.doc.empty());
    CHECK(k.doc.find('\n') == std::string_view::npos);
  }

  // Applying the defaults leaves each daemon's options at their built-in values.
  image_server::ImageServerOptions io, io_default;
  REQUIRE_FALSE(image_server::apply_config(c, io));
  CHECK(io.listen.str() == io_default.listen.str());
  CHECK(io.backend.kind == io_default.backend.kind);
  CHECK(io.backend.real_time == io_default.backend.real_time);
  CHECK(io.backend.bit_depth == io_default.backend.bit_depth);
  CHECK(io.backend.seed == io_default.backend.seed);
  CHECK(io.continuous == io_default.continuous);
  CHECK(io.session.frame_queue_depth == io_default.session.frame_queue_depth);
  CHECK(io.session.max_message_bytes == io_default.session.max_message_bytes);
  CHECK(io.session.heartbeat_interval == io_default.session.heartbeat_interval);
  CHECK(io.session.idle_timeout == io_default.session.idle_timeout);
  CHECK(io.shutdown_deadline == io_default.shutdown_deadline);
  CHECK(io.log_level == io_default.log_level);
  CHECK(io.port_file == io_default.port_file);
  control_server::ControlServerOptions co, co_default;
  REQUIRE_FALSE(control_server::apply_config(c, co));
  CHECK(co.listen.str() == co_default.listen.str());
  CHECK(co.link.image_server.str() == co_default.link.image_server.str());
  CHECK(co.session.frame_queue_depth == co_default.session.frame_queue_depth);
  CHECK(co.session.max_message_bytes == co_default.session.max_message_bytes);
  CHECK(co.link.session.max_message_bytes == co_default.link.session.max_message_bytes);
  CHECK(co.session.heartbeat_interval == co_default.session.heartbeat_interval);
  CHECK(co.link.session.idle_timeout == co_default.link.session.idle_timeout);
  CHECK(co.link.backoff_initial == co_default.link.backoff_initial);
  CHECK(co.link.backoff_max == co_default.link.backoff_max);
  CHECK(co.link.connect_timeout == co_default.link.connect_timeout);
  CHECK(co.link.request_timeout == co_default.link.request_timeout);
  CHECK(co.shutdown_deadline == co_default.shutdown_deadline);
  CHECK(co.log_level == co_default.log_level);

  // An endpoint that does not parse names where it came from.
  Config bad;
  bad.source = "/etc/semservo.toml";
  bad.origin["control_server.image_server"] = bad.source;
  bad.control_server.image_server = "sem-pc";
  CHECK(control_server::apply_config(bad, co).message() ==
        "/etc/semservo.toml: [control_server] image_server: endpoint 'sem-pc': no port "
        "(expected HOST:PORT)");
}

TEST_CASE("config: the printed configuration loads back to the same values", "[unit][config]") {
  TempDir d;
  write_file(d.path / "in.toml",
             "[image_server]\nlisten = \"0.0.0.0:9001\"\nbit_depth = 16\nreal_time = false\n"
             "[auth]\ncredentials = \"keys.toml\"\nlockout_s = 2.5\n"
             "[devices]\nstage_min_v = [-5, 10, 0]\nstage_max_um = [100, 60, 100]\n"
             "[quality]\nmin_structure_sigma = 0.1\n"
             "[scan]\ndwell_ns = 300\nmagnification = 5000\n"
             "[tasks.quality-monitor]\nframes = 10\nmin_snr_db = 6.5\nmethod = \"median\"\n"
             "save_frames = true\n"
             "[sim]\nspecimen = \"gold_on_carbon\"\n[sim.stage]\ncreep_gamma = 0.01\n");
  auto c = load_config((d.path / "in.toml").string());
  REQUIRE(c.ok());
  REQUIRE_FALSE(set_value(*c, "control_server", "queue_depth", "8", "--queue-depth"));
  const std::string printed = print_config(*c);
  CHECK_THAT(printed, Catch::Contains("# from --queue-depth"));
  CHECK_THAT(printed, Catch::Contains("queue_depth = 8"));
  CHECK_THAT(printed, Catch::Contains("(frames; [1, 1024])"));
  write_file(d.path / "printed.toml", printed);
  auto back = load_config((d.path / "printed.toml").string());
  REQUIRE(back.ok());
  Config expected = *c;  // a path left relative (a default) is printed as the daemon sees it
  expected.runs.dir = (fs::current_path() / "runs").string();
  for (const auto& k : schema()) {
    INFO(k.table << "." << k.name);
    CHECK(value_text(k, *back) == value_text(k, expected));
  }
  CHECK(back->scan == c->scan);
  CHECK(back->task_defaults == c->task_defaults);
  CHECK(back->sim_toml == c->sim_toml);
  CHECK(back->devices.stage_max_v[1] == Approx(70.0));  // narrowed once, not twice
  // The defaults alone round-trip too (min_snr_db = -inf, relative paths made absolute).
  write_file(d.path / "defaults.toml", print_config(Config{}));
  auto defaults = load_config((d.path / "defaults.toml").string());
  REQUIRE(defaults.ok());
  CHECK(defaults->quality.min_snr_db == Config{}.quality.min_snr_db);
  CHECK(defaults->runs.dir == (fs::current_path() / "runs").string());
}

TEST_CASE("config files in the repository load", "[unit][config]") {
  const fs::path corpus = source_dir() / "tests/fuzz/corpus/fuzz_config";
  for (const char* name : {"full.toml", "image_server.toml", "control_server.toml"}) {
    INFO(name);
    auto c = load_config((corpus / name).string());
    CHECK(c.ok());
    if (!c) WARN(c.error().message());
  }
  // bad.toml is the fuzzer's seed of a refused file.
  CHECK_FALSE(load_config((corpus / "bad.toml").string()).ok());
}

TEST_CASE("config: docs/configuration.md is the schema's reference", "[unit][config]") {
  const fs::path doc = source_dir() / "docs/configuration.md";
  const std::string generated = reference_markdown();
  if (std::getenv("SEMSERVO_WRITE_DOCS") != nullptr) write_file(doc, generated);
  INFO("regenerate with SEMSERVO_WRITE_DOCS=1 build/tests/unit/config/test_config");
  CHECK(read_file(doc) == generated);
  for (const auto& k : schema()) {
    std::string name(1, '`');
    name.append(k.name).push_back('`');
    CHECK_THAT(generated, Catch::Contains(name));
  }
}

TEST_CASE("config: the TOML examples in the docs load", "[unit][config]") {
  // Each ```toml block of docs/*.md that starts with a table of the schema is a configuration a
  // reader may copy: it must load (blocks of other files, a fault plan or a [sim] alone, differ).
  TempDir d;
  int checked = 0;
  for (const auto& entry : fs::directory_iterator(source_dir() / "docs")) {
    if (entry.path().extension() != ".md") continue;
    const std::string text = read_file(entry.path());
    for (std::size_t at = text.find("```toml\n"); at != std::string::npos;
         at = text.find("```toml\n", at + 1)) {
      const std::size_t begin = at + 8, end = text.find("```", begin);
      const std::string block = text.substr(begin, end - begin);
      const std::string first = block.substr(0, block.find('\n'));
      const auto close = first.find(']');
      if (first.empty() || first[0] != '[' || close == std::string::npos) continue;
      const auto names = key_names(first.substr(1, close - 1));
      if (names.empty()) continue;
      INFO(entry.path().filename().string() << ":\n" << block);
      write_file(d.path / "example.toml", block);
      auto c = load_config((d.path / "example.toml").string());
      CHECK(c.ok());
      if (!c) WARN(c.error().message());
      ++checked;
    }
  }
  CHECK(checked >= 2);  // protocol.md's daemon tables, devices.md's installation limits
}

TEST_CASE("config: [quality] max_jitter_px is the gate's jitter ceiling, inf = none",
          "[unit][config][jitter]") {
  TempDir d;
  const Config defaults;
  CHECK(std::isinf(defaults.quality.max_jitter_px));
  CHECK(value_text(*find_key("quality", "max_jitter_px"), defaults) == "inf");
  write_file(d.path / "c.toml", "[quality]\nmax_jitter_px = 0.25\n");
  auto c = load_config((d.path / "c.toml").string());
  REQUIRE(c.ok());
  CHECK(c->quality.max_jitter_px == 0.25);
  CHECK_THAT(load_error(d, "[quality]\nmax_jitter_px = -0.1\n"),
             Catch::Contains("[quality] max_jitter_px = -0.1 is outside [0, 100]"));
  CHECK_THAT(load_error(d, "[quality]\nmax_jitter_px = nan\n"), Catch::Contains("outside"));
  CHECK_THAT(load_error(d, "[quality]\nmax_jitter_px = \"small\"\n"),
             Catch::Contains("max_jitter_px"));
  // inf (the default) loads back from a printed configuration.
  write_file(d.path / "printed.toml", print_config(defaults));
  auto back = load_config((d.path / "printed.toml").string());
  REQUIRE(back.ok());
  CHECK(std::isinf(back->quality.max_jitter_px));
}

// --print-config on semservo-image-server, semservo-control-server and semservo: the effective
// configuration (defaults, file, command line) as TOML that loads back, and exit 0; a typo in
// the file stops each of them, naming the nearest key.
#include <filesystem>
#include <fstream>
#include <string>

#include <catch2/catch.hpp>

#include "rig_support.hpp"
#include "semservo/config/config.hpp"

using namespace semservo;
namespace fs = std::filesystem;

using test::run_command;

TEST_CASE("config: --print-config prints the effective configuration and exits 0",
          "[integration][config]") {
  const fs::path dir = test::make_rig_dir("print-config");
  const fs::path file = dir / "semservo.toml";
  std::ofstream(file) << "[image_server]\nbit_depth = 16\n[control_server]\nqueue_depth = 6\n"
                         "[client]\nserver = \"sem-pc:7002\"\n[runs]\ndir = \"runs\"\n";
  struct Case {
    const char* bin;
    std::string flags;
    const char* expect;  ///< a line the override gives
  };
  for (const auto& c :
       {Case{SEMSERVO_IMAGE_SERVER_BIN, "--listen 127.0.0.1:9001 --virtual-time",
             "listen = \"127.0.0.1:9001\"  # from --listen"},
        Case{SEMSERVO_CONTROL_SERVER_BIN, "--dashboard off", "listen = \"\"  # from --dashboard"},
        Case{SEMSERVO_CLI_BIN, "--server 127.0.0.1:7102",
             "server = \"127.0.0.1:7102\"  # from --server"}}) {
    INFO(c.bin);
    auto r = run_command(std::string(c.bin) + " --config " + file.string() + " " + c.flags +
                         " --print-config 2>&1");
    CHECK(r.exit_code == 0);
    CHECK_THAT(r.output, Catch::Contains(c.expect));
    CHECK_THAT(r.output, Catch::Contains("bit_depth = 16  # from " + file.string()));
    CHECK_THAT(r.output, Catch::Contains("# frames queued per subscriber"));
    CHECK_THAT(r.output, Catch::Contains("dir = \"" + (dir / "runs").string() + "\""));
    const fs::path printed = dir / "printed.toml";
    std::ofstream(printed) << r.output;
    auto back = config::load_config(printed.string());
    REQUIRE(back.ok());
    CHECK(back->image_server.bit_depth == 16);
    CHECK(back->control_server.queue_depth == 6);
    CHECK(back->runs.dir == (dir / "runs").string());
  }

  std::ofstream(file) << "[quality]\nmin_structure_sigm = 4\n";
  for (const char* bin :
       {SEMSERVO_IMAGE_SERVER_BIN, SEMSERVO_CONTROL_SERVER_BIN, SEMSERVO_CLI_BIN}) {
    INFO(bin);
    auto r = run_command(std::string(bin) + " --config " + file.string() + " --print-config 2>&1");
    CHECK(r.exit_code != 0);
    CHECK_THAT(r.output, Catch::Contains(file.string() + ": [quality] unknown key "
                                                         "'min_structure_sigm' (did you mean "
                                                         "'min_structure_sigma'?)"));
  }
  fs::remove_all(dir);
}

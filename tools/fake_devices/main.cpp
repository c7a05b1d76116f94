// semservo-fake-devices: starts a fake NV 40/3 piezo amplifier and a fake MM3A manipulator
// controller on pseudo-terminals and prints their device paths, so a driver (or a terminal
// program) can open them exactly as it would open /dev/ttyUSB0.
#include <atomic>
#include <chrono>
#include <csignal>
#include <cstdio>
#include <memory>
#include <thread>

#include <fmt/format.h>
#include <CLI/CLI.hpp>

#include "semservo/hw/fake_mm3a.hpp"
#include "semservo/hw/fake_nv40.hpp"
#include "semservo/sim/plants.hpp"
#include "semservo/sim/world.hpp"

namespace {
std::atomic<bool> g_stop{false};
void on_signal(int) { g_stop = true; }
}  // namespace

int main(int argc, char** argv) {
  using namespace semservo;
  CLI::App app{"Fake NV 40/3 and MM3A serial devices on pseudo-terminals"};
  std::string backend = "memory";
  std::string sim_config;
  double duration_s = 0;
  bool prompt = false, closed_loop = false;
  double status_every_s = 0;
  app.add_option("--backend", backend, "what the devices act on: memory | sim")
      ->check(CLI::IsMember({"memory", "sim"}));
  app.add_option("--sim-config", sim_config,
                 "World TOML for --backend sim (default config if empty)");
  app.add_option("--duration-s", duration_s, "exit after this many seconds (0 = until Ctrl-C)");
  app.add_flag("--prompt", prompt, "prefix NV 40/3 replies with the NV403CL> prompt");
  app.add_flag("--closed-loop", closed_loop,
               "behave as an NV 40/3 CLE with position sensors (memory backend only)");
  app.add_option("--status-every-s", status_every_s,
                 "print the plant state (voltages, true stage position) this often");
  CLI11_PARSE(app, argc, argv);

  std::shared_ptr<hw::PiezoPlant> piezo;
  std::shared_ptr<hw::ManipulatorPlant> manip;
  std::shared_ptr<sim::World> world;
  if (backend == "sim") {
    auto cfg = sim_config.empty() ? core::Result<sim::WorldConfig>(sim::WorldConfig{})
                                  : sim::WorldConfig::from_toml_file(sim_config);
    if (!cfg) {
      fmt::print(stderr, "semservo-fake-devices: {}\n", cfg.error().message());
      return 2;
    }
    auto w = sim::World::create(std::move(cfg.value()));
    if (!w) {
      fmt::print(stderr, "semservo-fake-devices: {}\n", w.error().message());
      return 2;
    }
    world = w.value();
    piezo = std::make_shared<sim::SimPiezoPlant>(world);
    manip = std::make_shared<sim::SimManipulatorPlant>(world);
    if (closed_loop) {
      fmt::print(stderr,
                 "semservo-fake-devices: --closed-loop needs position sensors; the "
                 "simulated stage has none\n");
      return 2;
    }
  } else {
    piezo = std::make_shared<hw::InMemoryPiezoPlant>(100.0 / 150.0, 0.0);
    manip = std::make_shared<hw::InMemoryManipulatorPlant>();
  }

  hw::FakeNv40::Options nv_opt;
  nv_opt.prompt = prompt;
  nv_opt.closed_loop_capable = closed_loop;
  hw::FakeNv40 nv40(piezo, nv_opt);
  hw::FakeMm3a mm3a(manip);
  if (auto st = nv40.start(); st) {
    fmt::print(stderr, "semservo-fake-devices: NV 40/3: {}\n", st.message());
    return 1;
  }
  if (auto st = mm3a.start(); st) {
    fmt::print(stderr, "semservo-fake-devices: MM3A: {}\n", st.message());
    return 1;
  }
  std::signal(SIGINT, on_signal);
  std::signal(SIGTERM, on_signal);
  // One line per device, machine-readable: "<device> <path>".
  fmt::print("nv40 {}\nmm3a {}\n", nv40.device_path(), mm3a.device_path());
  std::fflush(stdout);

  const auto t0 = std::chrono::steady_clock::now();
  auto next_status = t0;
  while (!g_stop) {
    const auto now = std::chrono::steady_clock::now();
    if (duration_s > 0 && now - t0 >= std::chrono::duration<double>(duration_s)) break;
    if (status_every_s > 0 && now >= next_status) {
      next_status = now + std::chrono::duration_cast<std::chrono::steady_clock::duration>(
                              std::chrono::duration<double>(status_every_s));
      std::string line = fmt::format("status voltages_v {:.3f} {:.3f} {:.3f}", piezo->voltage_v(0),
                                     piezo->voltage_v(1), piezo->voltage_v(2));
      if (world) {
        const auto um = world->true_stage_um();
        line += fmt::format(" true_stage_um {:.3f} {:.3f} {:.3f}", um[0], um[1], um[2]);
      }
      fmt::print("{}\n", line);
      std::fflush(stdout);
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  nv40.stop();
  mm3a.stop();
  return 0;
}

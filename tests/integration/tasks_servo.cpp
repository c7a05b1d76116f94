// The servo tasks end to end: the image server on the simulator (virtual clock) hosting the fake
// NV 40/3 on a pseudo-terminal, the control server driving it as its stage, everything through
// client_lib: calibrate, teach at A, move away, servo back with both methods; accuracy is scored
// against the simulator's true stage position. Losing the image server mid-servo stops motion.
#include <sys/stat.h>

#include <atomic>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <thread>

#include <catch2/catch.hpp>

#include "semservo/auth/net_auth.hpp"
#include "semservo/client/tasks.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/image_server/fake_devices_host.hpp"
#include "semservo/image_server/image_server.hpp"
#include "semservo/sim/world.hpp"

using namespace semservo;
using namespace std::chrono_literals;
namespace pb = semservo::v1;
namespace fs = std::filesystem;

namespace {

/// The single-image SNR estimate reads about 1 dB on these 300x micro-part frames (the estimator
/// reads low on undersampled frames), below the default 6 dB gate.
constexpr double kGateDb = -10.0;

class ServoRig {
 public:
  fs::path dir;
  std::shared_ptr<sim::World> world;
  std::unique_ptr<image_server::FakeDevicesHost> fakes;
  std::unique_ptr<image_server::ImageServer> image;
  std::unique_ptr<control_server::ControlServer> control;
  std::uint16_t control_port = 0;

  ServoRig() {
    static int n = 0;
    dir = fs::temp_directory_path() / ("semservo-it-servo-" + std::to_string(::getpid()) + "-" + std::to_string(++n));
    fs::remove_all(dir);
    fs::create_directories(dir);
    for (auto [id, role] : {std::pair{"ops", auth::Role::operator_}, std::pair{"link", auth::Role::operator_}}) {
      REQUIRE(auth::generate_key_file((dir / (std::string(id) + ".key")).string(), id, role).ok());
    }
    {
      std::ofstream creds(dir / "credentials.toml");
      for (const char* id : {"ops", "link"}) {
        std::ifstream f(dir / (std::string(id) + ".key"));
        creds << f.rdbuf() << "\n";
      }
    }
    ::chmod((dir / "credentials.toml").c_str(), 0600);

    // The image server's config: a 300x field of micro-parts, no drift (accuracy is scored
    // against the stage, and drift would move the target).
    const auto image_cfg = dir / "image.toml";
    std::ofstream(image_cfg) << "[sim]\nspecimen = \"microparts\"\ndrift = \"none\"\nmagnification = 300\n";
    image_server::ImageServerOptions io;
    io.listen = {"127.0.0.1", 0};
    io.backend.kind = "sim";
    io.backend.real_time = false;  // virtual clock: frames as fast as they render
    io.backend.config_file = image_cfg.string();
    io.backend.seed = 7;
    io.initial_params = {{"width", 512}, {"height", 512}, {"dwell_ns", 1440}};
    io.shutdown_deadline = std::chrono::milliseconds(500);
    auto be = image_server::make_backend(io.backend);
    world = be.world;
    REQUIRE(world);
    // The operator focuses before servoing (the focus tasks do it on a real session).
    REQUIRE_FALSE(world->set_param("focus_step", std::round(world->truth().best_focus_step)));
    auto host = image_server::FakeDevicesHost::start(world, (dir / "fake").string());
    REQUIRE(host.ok());
    fakes = std::move(host.value());
    REQUIRE(fs::exists(dir / "fake" / "devices.json"));

    const auto config = dir / "semservo.toml";
    std::ofstream(config) << "[auth]\ncredentials = \"credentials.toml\"\nkey_file = \"link.key\"\n"
                          << "[runs]\ndir = \"runs\"\n"
                          << "[devices]\nstage = \"nv40\"\nstage_port = \"" << fakes->nv40_path() << "\"\n";
    auto da = auth::load_daemon_auth(config.string(), "test");
    REQUIRE(da.ok());
    io.authenticator = da->server;
    image = std::make_unique<image_server::ImageServer>(io, std::move(be));
    auto ip = image->start();
    REQUIRE(ip.ok());

    control_server::ControlServerOptions co;
    co.listen = {"127.0.0.1", 0};
    co.link.image_server = {"127.0.0.1", *ip};
    co.link.backoff_initial = std::chrono::milliseconds(20);
    co.link.authenticate = da->upstream;
    co.authenticator = da->server;
    co.config_file = config.string();
    co.shutdown_deadline = std::chrono::milliseconds(500);
    control = std::make_unique<control_server::ControlServer>(co);
    auto cp = control->start();
    REQUIRE(cp.ok());
    control_port = *cp;
    const auto end = std::chrono::steady_clock::now() + 5s;
    while (!control->link().latest() && std::chrono::steady_clock::now() < end) std::this_thread::sleep_for(10ms);
    REQUIRE(control->link().latest());
  }

  ~ServoRig() {
    if (control) control->stop();
    control.reset();
    if (image) image->stop();
    image.reset();
    fakes.reset();
    std::error_code ec;
    fs::remove_all(dir, ec);
  }

  std::unique_ptr<client::Client> client() {
    client::ClientOptions o;
    auto creds = auth::load_credentials((dir / "ops.key").string());
    REQUIRE(creds.ok());
    o.authenticate = auth::make_client_authenticate(*creds);
    auto c = std::make_unique<client::Client>(o);
    auto st = c->connect("127.0.0.1", control_port);
    INFO(st.message());
    REQUIRE_FALSE(st);
    return c;
  }

  std::array<double, 2> truth_um() const {
    const auto t = world->true_stage_um();
    return {t[0], t[1]};
  }
  double pixel_um() const { return world->truth().pixel_size_nm * 1e-3; }
};

/// Runs a task to its end and records every commanded voltage in its progress.
struct Recorder {
  double min_v = 1e9, max_v = -1e9;
  int progress = 0;
  client::TaskClient::ProgressFn fn() {
    return [this](const pb::TaskProgress& p) {
      ++progress;
      for (const char* k : {"x_v", "y_v"}) {
        auto it = p.metrics().find(k);
        if (it == p.metrics().end()) continue;
        min_v = std::min(min_v, it->second);
        max_v = std::max(max_v, it->second);
      }
    };
  }
};

pb::TaskResult run_ok(client::TaskClient& tasks, const std::string& name, const client::TaskParams& params,
                      Recorder* rec = nullptr) {
  auto r = tasks.run(name, params, 60s, rec ? rec->fn() : client::TaskClient::ProgressFn{});
  INFO(name << ": " << (r.ok() ? r->status().reason() : r.error().message()));
  REQUIRE(r.ok());
  REQUIRE(r->state() == pb::TASK_STATE_SUCCEEDED);
  return *r;
}

double metric(const pb::TaskResult& r, const std::string& k) {
  auto it = r.metrics().find(k);
  return it == r.metrics().end() ? NAN : it->second;
}

}  // namespace

TEST_CASE("calibrate, teach, and servo back with Fourier and photometric laws (truth-scored)", "[integration][servo]") {
  ServoRig rig;
  auto c = rig.client();
  client::TaskClient tasks(*c);
  const double vx_a = 40, vy_a = 40;
  run_ok(tasks, "stage-move", {{"x", vx_a}, {"y", vy_a}});
  auto cal = run_ok(tasks, "calibrate-stage", {{"step_um", 4.0}});
  // cVp against the simulator: the stage is rotated by 2 deg from the scan axes. The scale is in
  // px per model micrometre (nominal gain until identify-hysteresis runs), so only its axes'
  // ratio is physical: both axes have the same gain in the simulator.
  CHECK(std::abs(std::abs(metric(cal, "rotation_deg")) - 2.0) < 3.0);
  CHECK(metric(cal, "scale_x_px_per_um") == Approx(metric(cal, "scale_y_px_per_um")).epsilon(0.1));

  for (const char* method : {"position-fourier", "position-photometric"}) {
    run_ok(tasks, "stage-move", {{"x", vx_a}, {"y", vy_a}});
    rig.world->advance_time_s(10);  // the operator records I* once the platform has crept to rest
    run_ok(tasks, "teach", {{"min_snr_db", kGateDb}});
    const auto p_star = rig.truth_um();
    // Several micrometres away: about 8 um in x and -4 um in y.
    run_ok(tasks, "stage-move", {{"x", vx_a + 12}, {"y", vy_a - 6}});
    std::this_thread::sleep_for(300ms);  // a few frames: the simulated piezo responds on the scan clock
    const auto away = rig.truth_um();
    const double away_px = std::hypot(away[0] - p_star[0], away[1] - p_star[1]) / rig.pixel_um();
    CHECK(away_px > 3.0);
    Recorder rec;
    const bool fourier = std::string(method) == "position-fourier";
    auto r = run_ok(tasks, method, {{"threshold_px", fourier ? 0.05 : 0.15}, {"min_snr_db", kGateDb}}, &rec);
    // At once: the last frames were scanned after the last move, and the platform keeps creeping.
    const auto end = rig.truth_um();
    const double err_px = std::hypot(end[0] - p_star[0], end[1] - p_star[1]) / rig.pixel_um();
    INFO(method << ": from " << away_px << " px to " << err_px << " px in " << metric(r, "iterations")
                << " iterations (estimated " << metric(r, "final_error_px") << " px)");
    WARN(method << ": from " << away_px << " px to " << err_px << " px (truth) in " << metric(r, "iterations")
                << " iterations, estimated " << metric(r, "final_error_px") << " px");
    CHECK(err_px < (fourier ? 0.1 : 0.3));
    CHECK(metric(r, "iterations") <= 20);
    CHECK(rec.progress > 0);
    CHECK(rec.min_v >= -20);
    CHECK(rec.max_v <= 130);
    for (int a = 0; a < 2; ++a) {
      CHECK(rig.world->stage_voltage_v(a) >= -20);
      CHECK(rig.world->stage_voltage_v(a) <= 130);
    }
  }
}

TEST_CASE("losing the image server during servoing stops motion and fails the run", "[integration][servo]") {
  ServoRig rig;
  auto c = rig.client();
  client::TaskClient tasks(*c);
  run_ok(tasks, "stage-move", {{"x", 40.0}, {"y", 40.0}});
  run_ok(tasks, "calibrate-stage", {{"step_um", 4.0}});
  run_ok(tasks, "teach", {{"min_snr_db", kGateDb}});
  run_ok(tasks, "stage-move", {{"x", 70.0}, {"y", 20.0}});
  std::atomic<int> seen{0};
  // A tiny gain keeps the loop creeping towards I* until the link goes.
  auto s = tasks.start("position-fourier", {{"gain_0", 0.02},
                                            {"min_snr_db", kGateDb},
                                            {"gain_inf", 0.02},
                                            {"max_iterations", std::int64_t{1000}},
                                            {"frame_timeout_ms", std::int64_t{1000}}});
  REQUIRE(s.ok());
  std::thread waiter;
  core::Result<pb::TaskResult> result = core::Error(core::Errc::internal, "not finished");
  waiter = std::thread([&] { result = tasks.wait(s->run_id(), 20s, [&](const pb::TaskProgress&) { ++seen; }); });
  const auto t_end = std::chrono::steady_clock::now() + 10s;
  while (seen < 3 && std::chrono::steady_clock::now() < t_end) std::this_thread::sleep_for(5ms);
  REQUIRE(seen >= 3);
  rig.image->stop();
  const auto killed = std::chrono::steady_clock::now();
  std::this_thread::sleep_for(1s);
  const double vx = rig.world->stage_voltage_v(0), vy = rig.world->stage_voltage_v(1);
  std::this_thread::sleep_for(1s);
  CHECK(rig.world->stage_voltage_v(0) == vx);  // nothing moved after the first second
  CHECK(rig.world->stage_voltage_v(1) == vy);
  waiter.join();
  const double s_to_end = std::chrono::duration<double>(std::chrono::steady_clock::now() - killed).count();
  REQUIRE(result.ok());
  CHECK(result->state() == pb::TASK_STATE_FAILED);
  INFO(result->status().reason());
  CHECK_FALSE(result->status().reason().empty());
  CHECK(s_to_end < 10);
}

TEST_CASE("identify-hysteresis measures the piezo loop from images", "[integration][servo]") {
  ServoRig rig;
  auto c = rig.client();
  client::TaskClient tasks(*c);
  auto r = run_ok(tasks, "identify-hysteresis", {{"step_v", 5.0}, {"operators", std::int64_t{12}}, {"axes", std::string("x")}, {"min_snr_db", kGateDb}});
  const double loop = metric(r, "x_loop_width_pct"), resid = metric(r, "x_pi_fit_residual_pct");
  const double range = metric(r, "x_range_um");
  WARN("x: loop " << loop << " %, PI fit residual " << resid << " %, range " << range << " um");
  // The simulated stage: about 100 um over -19..110 V with a 10-15 % loop (thesis fig. 5.7).
  CHECK(range == Approx(100).epsilon(0.3));
  CHECK(loop > 5);
  CHECK(loop < 25);
  CHECK(resid < 3);
  for (int a = 0; a < 2; ++a) CHECK(rig.world->stage_voltage_v(a) == Approx(-19).margin(0.01));
}

// Fault injection: the disk fills up while a task writes its run directory. The runs directory
// is a 64 KiB tmpfs when the test may mount one (root), otherwise file writes are capped with
// RLIMIT_FSIZE (SIGXFSZ ignored, so writes fail with EFBIG as they would with ENOSPC). Either
// way the task must end Failed with a reason, every request gets a final answer, and the
// control server keeps serving.
#include <sys/mount.h>
#include <sys/resource.h>

#include <csignal>
#include <cstdio>
#include <fstream>

#include <catch2/catch.hpp>

#include "faults_rig.hpp"

using namespace semservo;
using namespace semservo::faults;

namespace {

/// A small filesystem for the runs directory, or a per-process file size cap.
class TinyDisk {
 public:
  explicit TinyDisk(const fs::path& dir) : dir_(dir) {
    fs::create_directories(dir_);
    if (::geteuid() == 0 && ::mount("tmpfs", dir_.c_str(), "tmpfs", 0, "size=64k") == 0) {
      mounted_ = true;
      WARN("runs directory on a 64 KiB tmpfs");
    } else {
      std::signal(SIGXFSZ, SIG_IGN);
      ::getrlimit(RLIMIT_FSIZE, &old_);
      rlimit lim = old_;
      lim.rlim_cur = 48 * 1024;
      capped_ = ::setrlimit(RLIMIT_FSIZE, &lim) == 0;
      REQUIRE(capped_);
      WARN("cannot mount a tmpfs here; capping file size at 48 KiB with RLIMIT_FSIZE");
    }
  }
  ~TinyDisk() {
    if (mounted_) ::umount2(dir_.c_str(), MNT_DETACH);
    if (capped_) ::setrlimit(RLIMIT_FSIZE, &old_);
  }
  bool mounted() const { return mounted_; }
  /// Fills the tmpfs completely (no-op with the file size cap: every big write fails anyway).
  void fill() {
    if (!mounted_) return;
    std::ofstream f(dir_ / "filler", std::ios::binary);
    std::string block(4096, 'x');
    for (int i = 0; i < 64 && f.write(block.data(), static_cast<std::streamsize>(block.size()));
         ++i) {
    }
  }

 private:
  fs::path dir_;
  bool mounted_ = false, capped_ = false;
  rlimit old_{};
};

}  // namespace

TEST_CASE(
    "faults: disk full while a task writes its run directory fails the task with a reason, the "
    "daemon keeps running",
    "[integration][faults]") {
  TempDir tmp("disk");
  const fs::path runs = tmp.path / "runs";
  TinyDisk disk(runs);
  // 256 x 256 frames: each saved TIFF (64 KiB) is larger than the disk or the size cap.
  RigConfig cfg;
  cfg.runs_dir = runs;
  cfg.width = cfg.height = 256;
  cfg.dwell_ns = 50;
  FaultRig rig(cfg);
  rig.start_image_server();
  rig.start_control_server();
  REQUIRE(rig.service_error().empty());
  auto& c = rig.client();
  REQUIRE(c.grab(true, 5s).ok());

  auto started = FaultRig::start_task(
      c, "quality-monitor",
      {{"frames", integer(3)}, {"save_frames", flag(true)}, {"min_snr_db", number(-20)}});
  if (started.has_status()) {
    // Refused before it ran (the run directory could not be created): a reason, not silence.
    CHECK(started.status().code() != pb::OK);
    CHECK_FALSE(started.status().reason().empty());
  } else {
    REQUIRE(started.has_task_started());
    auto res = rig.events().wait(started.task_started().run_id(), 15s);
    REQUIRE(res);
    CAPTURE(res->status().reason());
    CHECK(res->state() == pb::TASK_STATE_FAILED);
    // The reason names the file and what the system said.
    CHECK_THAT(res->status().reason(),
               Catch::Contains("cannot write") && Catch::Contains(runs.string()));
    CHECK_THAT(res->status().reason(),
               Catch::Contains("No space left on device") || Catch::Contains("File too large"));
    // No truncated frame is left behind as if it were a record.
    CHECK_FALSE(fs::exists(fs::path(res->run_dir()) / "frames" / "first.tiff"));
  }
  CHECK(rig.control_alive());
  CHECK(c.grab(true, 5s).ok());

  // Completely full: the next run cannot even create its directory; still an answer with a reason.
  disk.fill();
  auto again = FaultRig::start_task(c, "quality-monitor",
                                    {{"frames", integer(1)}, {"min_snr_db", number(-20)}});
  if (again.has_status()) {
    CHECK(again.status().code() != pb::OK);
    CHECK_FALSE(again.status().reason().empty());
  } else {
    REQUIRE(again.has_task_started());
    auto res = rig.events().wait(again.task_started().run_id(), 15s);
    REQUIRE(res);  // a final status, whatever it is
    if (disk.mounted()) {
      CHECK(res->state() == pb::TASK_STATE_FAILED);
      CHECK_FALSE(res->status().reason().empty());
    }
  }
  CHECK(rig.control_alive());
  auto st = c.status();
  REQUIRE(st.ok());
  CHECK(st->image_server_connected());
}

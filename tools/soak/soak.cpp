// semservo-soak: a long run under load, faults and misbehaving clients, with pass criteria.
//
// The image server runs as a child process (the real semservo-image-server daemon, streaming
// continuously) and is killed and restarted a few times (alternately SIGTERM and SIGKILL). The
// control server runs in this process with the real task service (task runner, run directories)
// and keeps running tasks: drift compensation and autofocus when the build registers them,
// otherwise quality-monitor runs and frame grabs (the output says which). Clients built on
// client_lib connect, subscribe, grab, get/set parameters and disconnect at random; raw-socket
// clients misbehave (slow readers, half-open connections, garbage bytes, oversized lengths).
// Pass criteria printed at the end: no crash, no deadlock, resident memory growth <= 5% after
// warm-up for each daemon (the image server's within its last life), frame sequence numbers
// never backwards for a subscriber, every task ends with a final status, and a clean shutdown.
#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <signal.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>
#if defined(__GLIBC__)
#include <malloc.h>
#endif

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <mutex>
#include <numeric>
#include <optional>
#include <random>
#include <regex>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include <fmt/format.h>
#include <fmt/ranges.h>
#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>

#include "semservo/client/client.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/core/process.hpp"
#include "semservo/net/framing.hpp"
#include "semservo/proto/task_state.hpp"
#include "semservo/tasks/service.hpp"

namespace fs = std::filesystem;
namespace pb = semservo::v1;
using namespace semservo;
using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;

namespace {

std::atomic<bool> g_stop{false};

double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

/// Resident set size of a process in KiB (VmRSS), 0 if unreadable.
long rss_kib(pid_t pid) {
  std::ifstream f(fmt::format("/proc/{}/status", pid));
  std::string line;
  while (std::getline(f, line)) {
    if (line.rfind("VmRSS:", 0) == 0) return std::stol(line.substr(6));
  }
  return 0;
}

/// One line on where this process's memory is: resident anonymous and file-backed pages
/// (VmRSS counts the shared libraries' pages too), and what malloc holds against what is in use.
std::string memory_breakdown() {
  long anon = 0, file = 0;
  {
    std::ifstream f("/proc/self/status");
    std::string line;
    while (std::getline(f, line)) {
      if (line.rfind("RssAnon:", 0) == 0) anon = std::stol(line.substr(8));
      if (line.rfind("RssFile:", 0) == 0) file = std::stol(line.substr(8));
    }
  }
  std::string s = fmt::format("anon {} KiB, file {} KiB", anon, file);
#if defined(__GLIBC__)
  const auto mi = ::mallinfo2();
  s += fmt::format("; malloc in use {} KiB, held {} KiB (free in arenas {} KiB, mmapped {} KiB)",
                   mi.uordblks / 1024, (mi.arena + mi.hblkhd) / 1024, mi.fordblks / 1024,
                   mi.hblkhd / 1024);
#endif
  return s;
}

std::uint16_t free_port() {
  int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  ::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a);
  socklen_t len = sizeof a;
  ::getsockname(fd, reinterpret_cast<sockaddr*>(&a), &len);
  ::close(fd);
  return ntohs(a.sin_port);
}

/// Counters shared by every worker.
struct Stats {
  std::atomic<std::uint64_t> frames{0}, subscriptions{0}, disconnects{0}, grabs{0}, grab_errors{0};
  std::atomic<std::uint64_t> params_set{0}, params_refused_as_expected{0}, params_held{0},
      param_errors{0};
  std::atomic<std::uint64_t> garbage_conns{0}, oversized_conns{0}, half_open_conns{0},
      slow_readers{0};
  std::atomic<std::uint64_t> misbehaving_closed_by_server{0}, misbehaving_left_open{0};
  std::atomic<std::uint64_t> backwards{0}, duplicates{0}, restarts{0};
  std::atomic<std::uint64_t> status_checks{0}, status_failures{0};
  std::atomic<std::uint64_t> max_status_ms{0};
  std::mutex m;
  std::map<std::string, std::map<std::string, int>> task_outcomes;  // task -> state -> count
  // task -> reason with its numbers replaced by '#' (so like failures group) -> (count, first
  // reason as sent)
  std::map<std::string, std::map<std::string, std::pair<int, std::string>>> failure_reasons;
  std::vector<std::string> unfinished_tasks, problems;
  void problem(std::string s) {
    std::lock_guard lk(m);
    if (problems.size() < 50) problems.push_back(std::move(s));
  }
};

/// The image server child process.
class ImageServerProcess {
 public:
  ImageServerProcess(std::string bin, std::uint16_t port, std::vector<std::string> extra)
      : bin_(std::move(bin)), port_(port), extra_(std::move(extra)) {}
  ~ImageServerProcess() { kill_now(SIGKILL); }

  bool spawn() {
    std::vector<std::string> args{bin_, "--listen", fmt::format("127.0.0.1:{}", port_),
                                  "--log-level", "warn"};
    args.insert(args.end(), extra_.begin(), extra_.end());
    pid_t p = ::fork();
    if (p < 0) return false;
    if (p == 0) {
      std::vector<char*> argv;
      for (auto& a : args) argv.push_back(a.data());
      argv.push_back(nullptr);
      ::execv(bin_.c_str(), argv.data());
      std::_Exit(127);
    }
    pid_ = p;
    return true;
  }
  /// Sends `sig` and reaps the child; returns its wait status, or nullopt if it was not running.
  std::optional<int> kill_now(int sig, std::chrono::milliseconds grace = 5000ms) {
    if (pid_ <= 0) return std::nullopt;
    ::kill(pid_, sig);
    int status = 0;
    const auto until = Clock::now() + grace;
    while (::waitpid(pid_, &status, WNOHANG) == 0) {
      if (Clock::now() > until) {
        ::kill(pid_, SIGKILL);
        ::waitpid(pid_, &status, 0);
        status = -1;  // did not stop within the grace period
        break;
      }
      std::this_thread::sleep_for(10ms);
    }
    pid_ = -1;
    return status;
  }
  /// Non-blocking: the wait status if the child exited by itself.
  std::optional<int> exited() {
    if (pid_ <= 0) return std::nullopt;
    int status = 0;
    if (::waitpid(pid_, &status, WNOHANG) == pid_) {
      pid_ = -1;
      return status;
    }
    return std::nullopt;
  }
  pid_t pid() const { return pid_; }

 private:
  std::string bin_;
  std::uint16_t port_;
  std::vector<std::string> extra_;
  pid_t pid_ = -1;
};

/// A raw TCP connection for the misbehaving clients.
class RawConn {
 public:
  explicit RawConn(std::uint16_t port) {
    fd_ = ::socket(AF_INET, SOCK_STREAM, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_port = htons(port);
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    ok_ = ::connect(fd_, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0;
  }
  ~RawConn() { ::close(fd_); }
  bool ok() const { return ok_; }
  bool write(const std::string& b) {
    std::size_t off = 0;
    while (off < b.size()) {
      ssize_t n = ::send(fd_, b.data() + off, b.size() - off, MSG_NOSIGNAL);
      if (n <= 0) return false;
      off += static_cast<std::size_t>(n);
    }
    return true;
  }
  bool send(const net::Envelope& e) {
    std::string body;
    e.SerializeToString(&body);
    std::string w(4, '\0');
    net::put_length_prefix(static_cast<std::uint32_t>(body.size()), w.data());
    return write(w + body);
  }
  /// Reads and discards until the peer closes (true) or `timeout` passes (false).
  bool wait_closed(std::chrono::milliseconds timeout, std::size_t read_chunk = 65536,
                   std::chrono::milliseconds pause = 0ms) {
    const auto until = Clock::now() + timeout;
    std::vector<char> buf(read_chunk);
    while (Clock::now() < until && !g_stop) {
      pollfd p{fd_, POLLIN, 0};
      if (::poll(&p, 1, 100) <= 0) continue;
      ssize_t n = ::recv(fd_, buf.data(), buf.size(), 0);
      if (n <= 0) return true;
      if (pause.count()) std::this_thread::sleep_for(pause);
    }
    return false;
  }

 private:
  int fd_ = -1;
  bool ok_ = false;
};

net::Envelope hello_env() {
  net::Envelope h;
  h.mutable_hello()->set_protocol_version(1);
  h.mutable_hello()->set_min_protocol_version(1);
  h.mutable_hello()->set_software("semservo-soak");
  h.mutable_hello()->set_peer_kind("client");
  return h;
}

/// Checks that sequence numbers never go backwards, except across an image-server restart
/// (a new image-server process numbers its frames from the start again).
class SequenceCheck {
 public:
  SequenceCheck(Stats& s, control_server::ControlServer& cs) : s_(s), cs_(cs) {}
  void on_frame(std::uint64_t seq) {
    const auto reconnects = cs_.link().stats().reconnects;
    const auto restarts = s_.restarts.load();
    if (have_ && reconnects == reconnects_ && restarts == restarts_) {
      if (seq < last_) {
        ++s_.backwards;
        s_.problem(fmt::format("sequence went backwards: {} after {}", seq, last_));
      } else if (seq == last_) {
        ++s_.duplicates;
      }
    }
    have_ = true;
    last_ = seq;
    reconnects_ = reconnects;
    restarts_ = restarts;
    ++s_.frames;
  }

 private:
  Stats& s_;
  control_server::ControlServer& cs_;
  bool have_ = false;
  std::uint64_t last_ = 0, reconnects_ = 0, restarts_ = 0;
};

struct Options {
  double minutes = 30;
  double warmup_fraction = 0.2;
  int restarts = 3;
  std::uint64_t seed = 1;
  int subscribers = 3;
  std::string image_server_bin;
  std::string backend = "sim";
  int width = 256, height = 256;
  double dwell_ns = 300;
  bool keep_runs = false;
};

/// Everything the task loop needs to know about the tasks this build has.
struct TaskPlan {
  std::vector<std::pair<std::string, std::map<std::string, pb::Value>>> tasks;
  std::string description;
};

pb::Value integer(std::int64_t v) {
  pb::Value x;
  x.set_integer(v);
  return x;
}
pb::Value number(double v) {
  pb::Value x;
  x.set_number(v);
  return x;
}
pb::Value flag(bool v) {
  pb::Value x;
  x.set_flag(v);
  return x;
}

TaskPlan plan_tasks(tasks::TaskRunner* runner) {
  TaskPlan p;
  std::vector<std::string> found;
  if (runner) {
    for (const auto* t : runner->registry().list()) {
      const std::string& n = t->name;
      const bool drift = n.find("drift") != std::string::npos;
      const bool focus = n.find("autofocus") != std::string::npos || n == "focus";
      if (drift || focus) {
        p.tasks.push_back({n, {}});
        found.push_back(n);
      }
    }
  }
  // quality-monitor always runs as well (an observer, alongside the hardware tasks).
  p.tasks.push_back({"quality-monitor",
                     {{"frames", integer(30)},
                      {"min_snr_db", number(-20)},
                      {"save_frames", flag(false)},
                      {"timeout_ms", integer(3000)}}});
  if (!runner) {
    p.description = "no task service: frame grabs only";
  } else if (found.empty()) {
    p.description =
        "drift compensation and autofocus tasks are not in this build: running quality-monitor and "
        "frame grabs";
  } else {
    p.description = "running " + fmt::format("{}", fmt::join(found, ", ")) +
                    " and quality-monitor, plus frame grabs";
  }
  return p;
}

/// Waits for task results pushed to a client, keyed by run id.
class ResultBox {
 public:
  void on(const net::Envelope& e) {
    if (!e.has_task_result()) return;
    std::lock_guard lk(m_);
    results_[e.task_result().run_id()] = e.task_result();
    cv_.notify_all();
  }
  std::optional<pb::TaskResult> wait(const std::string& id, std::chrono::milliseconds t) {
    std::unique_lock lk(m_);
    cv_.wait_for(lk, t, [&] { return results_.count(id) > 0; });
    auto it = results_.find(id);
    if (it == results_.end()) return std::nullopt;
    auto r = it->second;
    results_.erase(it);
    return r;
  }

 private:
  std::mutex m_;
  std::condition_variable cv_;
  std::map<std::string, pb::TaskResult> results_;
};

}  // namespace

int main(int argc, char** argv) {
  // The control server runs in this process: the same allocator settings as its daemon.
  semservo::core::limit_malloc_arenas();
  CLI::App app{"semservo-soak: long run with faults and misbehaving clients; prints pass criteria"};
  Options o;
  app.add_option("--minutes", o.minutes, "duration in minutes (default 30)")
      ->check(CLI::PositiveNumber);
  app.add_option("--warmup-fraction", o.warmup_fraction,
                 "share of the run treated as warm-up for the memory check")
      ->check(CLI::Range(0.05, 0.8));
  app.add_option("--restarts", o.restarts, "image server restarts (default 3)")
      ->check(CLI::Range(0, 100));
  app.add_option("--seed", o.seed, "random seed");
  app.add_option("--subscribers", o.subscribers, "long-lived subscribers (default 3)")
      ->check(CLI::Range(1, 32));
  app.add_option("--image-server-bin", o.image_server_bin, "path of semservo-image-server")
      ->required();
  app.add_option("--backend", o.backend,
                 "image server backend: sim (falls back to synthetic) or synthetic");
  app.add_option("--width", o.width, "frame width")->check(CLI::Range(64, 4096));
  app.add_option("--height", o.height, "frame height")->check(CLI::Range(64, 4096));
  app.add_option("--dwell-ns", o.dwell_ns, "dwell time per pixel (real time)");
  app.add_flag("--keep-runs", o.keep_runs,
               "keep the tasks' run directories (their path is printed) to look into failures");
  CLI11_PARSE(app, argc, argv);
  spdlog::set_level(spdlog::level::err);
  ::signal(SIGPIPE, SIG_IGN);

  const auto t0 = Clock::now();
  const double total_s = o.minutes * 60.0;
  const double warmup_s = total_s * o.warmup_fraction;
  Stats st;
  std::mt19937_64 rng(o.seed);

  const fs::path tmp = fs::temp_directory_path() / fmt::format("semservo-soak-{}", ::getpid());
  fs::create_directories(tmp / "runs");
  {
    std::ofstream f(tmp / "semservo.toml");
    f << "[runs]\ndir = \"" << (tmp / "runs").string() << "\"\n";
    // The soak's small fast frames read low SNR: a gate at -20 dB lets autofocus and drift
    // compensation run their loops instead of refusing every frame.
    f << "[quality]\nmin_snr_db = -20\n";
  }

  // --- image server child ---
  const std::uint16_t image_port = free_port();
  std::vector<std::string> scan_args{"--set", fmt::format("width={}", o.width),
                                     "--set", fmt::format("height={}", o.height),
                                     "--set", fmt::format("dwell_ns={}", o.dwell_ns)};
  std::string backend = o.backend;
  std::unique_ptr<ImageServerProcess> image;
  auto image_up = [&](std::chrono::milliseconds t) {
    client::ClientOptions co;
    co.server_kind = "image server";
    client::Client c(co);
    const auto until = Clock::now() + t;
    while (Clock::now() < until) {
      if (!c.connect("127.0.0.1", image_port, 500ms)) return true;
      if (image->exited()) return false;
      std::this_thread::sleep_for(50ms);
    }
    return false;
  };
  auto make_image = [&](const std::string& be) {
    auto args = scan_args;
    args.insert(args.begin(), {"--backend", be});
    image = std::make_unique<ImageServerProcess>(o.image_server_bin, image_port, args);
    return image->spawn() && image_up(10s);
  };
  if (!make_image(backend)) {
    if (backend == "synthetic") {
      std::fprintf(stderr, "soak: the image server did not start (%s)\n",
                   o.image_server_bin.c_str());
      return 2;
    }
    image->kill_now(SIGKILL);
    backend = "synthetic";
    std::printf("soak: backend '%s' is not available in this image server; using synthetic\n",
                o.backend.c_str());
    if (!make_image(backend)) {
      std::fprintf(stderr, "soak: the image server did not start (%s)\n",
                   o.image_server_bin.c_str());
      return 2;
    }
  }

  // --- control server in this process, with the real task service ---
  control_server::ControlServerOptions co;
  co.listen = {"127.0.0.1", 0};
  co.link.image_server = {"127.0.0.1", image_port};
  co.link.backoff_initial = 50ms;
  co.link.backoff_max = 1000ms;
  co.config_file = (tmp / "semservo.toml").string();
  tasks::TaskRunner* runner = nullptr;
  std::string service_error;
  control_server::ControlServer control(
      co,
      [&](control_server::ImageLink& link, const control_server::ControlServerOptions& opts)
          -> std::unique_ptr<control_server::TaskService> {
        auto s = tasks::make_runner_task_service(link, opts);
        if (!s) {
          service_error = s.error().message();
          return nullptr;
        }
        runner = tasks::runner_of(**s);
        return std::move(*s);
      });
  auto cport = control.start();
  if (!cport) {
    std::fprintf(stderr, "soak: control server did not start: %s\n",
                 cport.error().message().c_str());
    return 2;
  }
  const std::uint16_t port = *cport;
  const TaskPlan plan = plan_tasks(runner);
  std::printf(
      "soak: %.1f min, image server pid %d (%s backend, %dx%d, dwell %.0f ns) on %u, control "
      "server on %u\n",
      o.minutes, image->pid(), backend.c_str(), o.width, o.height, o.dwell_ns, image_port, port);
  std::printf(
      "soak: tasks: %s%s\n", plan.description.c_str(),
      service_error.empty() ? "" : (" (task service error: " + service_error + ")").c_str());
  std::fflush(stdout);

  std::vector<std::thread> workers;

  // Long-lived subscribers: sequence check on every frame.
  for (int i = 0; i < o.subscribers; ++i) {
    workers.emplace_back([&, i] {
      while (!g_stop) {
        client::Client c;
        if (c.connect("127.0.0.1", port, 2000ms)) {
          std::this_thread::sleep_for(200ms);
          continue;
        }
        // Frame callbacks run on the client's one network thread: no lock needed.
        auto check = std::make_shared<SequenceCheck>(st, control);
        if (c.subscribe([check](const core::FramePtr& f) { check->on_frame(f->header.sequence); },
                        static_cast<std::uint32_t>(2 + i))) {
          continue;
        }
        ++st.subscriptions;
        while (!g_stop && c.connected()) std::this_thread::sleep_for(100ms);
        c.unsubscribe();
      }
    });
  }

  // Churn: connect, subscribe or grab or get/set parameters, disconnect at random.
  workers.emplace_back([&] {
    std::mt19937_64 r(o.seed * 7 + 1);
    std::uniform_int_distribution<int> what(0, 5);
    while (!g_stop) {
      client::ClientOptions copt;
      copt.request_timeout = 5000ms;
      client::Client c(copt);
      if (c.connect("127.0.0.1", port, 2000ms)) {
        std::this_thread::sleep_for(100ms);
        continue;
      }
      switch (what(r)) {
        case 0:
        case 1: {
          auto check = std::make_shared<SequenceCheck>(st, control);
          if (!c.subscribe(
                  [check](const core::FramePtr& f) { check->on_frame(f->header.sequence); })) {
            ++st.subscriptions;
            std::this_thread::sleep_for(std::chrono::milliseconds(100 + r() % 3000));
          }
          break;
        }
        case 2: {
          auto g = c.grab(r() % 2 == 0, 3000ms);
          (g ? st.grabs : st.grab_errors)++;
          break;
        }
        case 3: {
          const double b = static_cast<double>(r() % 101);
          if (auto sr = c.set_param("brightness", b))
            ++st.params_set;
          else if (sr.error().code == make_error_code(core::Errc::busy))
            ++st.params_held;  // a task holds the imaging
          else
            ++st.param_errors;
          if (!c.get_param("magnification")) ++st.param_errors;
          break;
        }
        case 4: {
          // Invalid values must be refused with a reason.
          auto bad = c.set_param("dwell_ns", -5);
          if (!bad && !bad.error().message().empty())
            ++st.params_refused_as_expected;
          else
            st.problem("an invalid dwell_ns was not refused");
          break;
        }
        default: {
          // Slow reader: a callback that takes 150 ms per frame; the server must drop, not queue.
          ++st.slow_readers;
          auto check = std::make_shared<SequenceCheck>(st, control);
          if (!c.subscribe(
                  [check](const core::FramePtr& f) {
                    check->on_frame(f->header.sequence);
                    std::this_thread::sleep_for(150ms);
                  },
                  2)) {
            std::this_thread::sleep_for(std::chrono::milliseconds(2000 + r() % 4000));
          }
        }
      }
      ++st.disconnects;
      c.close();
    }
  });

  // Misbehaving raw clients, each on its own short-lived detached thread (at most 4 at once;
  // detached so finished ones free their stacks during a long run).
  std::atomic<int> running{0};
  workers.emplace_back([&] {
    std::mt19937_64 r(o.seed * 13 + 5);
    while (!g_stop) {
      std::this_thread::sleep_for(std::chrono::milliseconds(300 + r() % 700));
      if (running.load() >= 4) continue;
      const int kind = static_cast<int>(r() % 4);
      const std::uint64_t sub_seed = r();
      ++running;
      std::thread([&, kind, sub_seed] {
        std::mt19937_64 rr(sub_seed);
        RawConn c(port);
        if (c.ok()) {
          bool closed = false;
          switch (kind) {
            case 0: {  // garbage bytes from the first byte on
              ++st.garbage_conns;
              std::string g(64 + rr() % 4096, '\0');
              for (auto& ch : g) ch = static_cast<char>(rr());
              c.write(g);
              // A garbage length prefix may look like a message still arriving: the idle
              // timeout (10 s) closes it then.
              closed = c.wait_closed(15s);
              break;
            }
            case 1: {  // oversized length after a valid hello
              ++st.oversized_conns;
              c.send(hello_env());
              c.write(std::string("\xf0\xff\xff\xff", 4) + std::string(64, 'x'));
              closed = c.wait_closed(5s);
              break;
            }
            case 2: {  // half-open: hello, subscribe, then neither read nor write
              ++st.half_open_conns;
              c.send(hello_env());
              net::Envelope s;
              s.set_request_id(1);
              s.mutable_subscribe()->set_queue_depth(1);
              c.send(s);
              for (int i = 0; i < 120 && !g_stop; ++i) std::this_thread::sleep_for(100ms);
              closed = c.wait_closed(10s);
              break;
            }
            default: {  // very slow raw reader: 512 bytes every 50 ms
              ++st.slow_readers;
              c.send(hello_env());
              net::Envelope s;
              s.set_request_id(1);
              s.mutable_subscribe();
              c.send(s);
              c.wait_closed(8s, 512, 50ms);
              closed = true;  // we leave; nothing to assert about who closes
              break;
            }
          }
          if (g_stop && !closed) {
          } else if (closed) {
            ++st.misbehaving_closed_by_server;
          } else {
            ++st.misbehaving_left_open;
            st.problem(fmt::format(
                "a misbehaving connection (kind {}) was not closed by the server", kind));
          }
        }
        --running;
      }).detach();
    }
  });

  // Tasks: start, wait for the final status, record.
  workers.emplace_back([&] {
    client::Client c;
    ResultBox box;
    std::size_t k = 0;
    while (!g_stop) {
      if (!c.connected()) {
        if (c.connect("127.0.0.1", port, 2000ms)) {
          std::this_thread::sleep_for(200ms);
          continue;
        }
        c.set_message_handler([&box](const net::Envelope& e) { box.on(e); });
      }
      const auto& [name, params] = plan.tasks[k++ % plan.tasks.size()];
      net::Envelope e;
      e.mutable_task_request()->set_task(name);
      for (const auto& [pk, pv] : params) (*e.mutable_task_request()->mutable_params())[pk] = pv;
      auto r = c.request(e, 5000ms);
      if (!r) {
        std::this_thread::sleep_for(200ms);
        continue;
      }
      if (r->has_status()) {
        if (r->status().code() != pb::BUSY && r->status().code() != pb::UNIMPLEMENTED)
          st.problem(fmt::format("task {} refused: {}", name, r->status().reason()));
        std::this_thread::sleep_for(500ms);
        continue;
      }
      if (!r->has_task_started()) continue;
      const std::string id = r->task_started().run_id();
      auto res = box.wait(id, 180s);
      if (!res) {
        // Ask once more: a finished run's result is sent again to a new watcher.
        net::Envelope q;
        q.mutable_task_status_request()->set_run_id(id);
        (void)c.request(q, 5000ms);
        res = box.wait(id, 10s);
      }
      std::lock_guard lk(st.m);
      if (!res) {
        st.unfinished_tasks.push_back(id);
        continue;
      }
      st.task_outcomes[name][pb::task_state_name(res->state())]++;
      if (res->state() == pb::TASK_STATE_FAILED) {
        static const std::regex number("[0-9]+(\\.[0-9]+)?");
        const std::string& why = res->status().reason();
        auto& [count, example] = st.failure_reasons[name][std::regex_replace(why, number, "#")];
        if (count++ == 0) example = why;
      }
    }
  });

  // Monitor: liveness of both daemons, memory, restarts.
  std::vector<std::pair<double, long>> rss;  // (t, KiB) of this process (control server + clients)
  std::vector<std::pair<double, long>> image_rss;
  int consecutive_status_failures = 0;
  bool deadlock = false, image_crash = false;
  std::string image_crash_reason;
  std::vector<double> restart_at;
  for (int i = 1; i <= o.restarts; ++i)
    restart_at.push_back(total_s * (0.25 + 0.6 * i / (o.restarts + 1)));
  std::size_t next_restart = 0;
  client::Client mon;
  while (seconds_since(t0) < total_s) {
    std::this_thread::sleep_for(1s);
    const double t = seconds_since(t0);
    if (!mon.connected()) (void)mon.connect("127.0.0.1", port, 2000ms);
    const auto q0 = Clock::now();
    auto s = mon.status();
    const auto ms = static_cast<std::uint64_t>(
        std::chrono::duration_cast<std::chrono::milliseconds>(Clock::now() - q0).count());
    ++st.status_checks;
    st.max_status_ms = std::max(st.max_status_ms.load(), ms);
    if (!s) {
      ++st.status_failures;
      if (++consecutive_status_failures >= 5) {
        deadlock = true;
        st.problem(
            fmt::format("control server did not answer status 5 times in a row at t={:.0f} s: {}",
                        t, s.error().message()));
        break;
      }
    } else {
      consecutive_status_failures = 0;
    }
    if (auto ex = image->exited()) {
      image_crash = true;
      image_crash_reason = WIFSIGNALED(*ex) ? fmt::format("killed by signal {}", WTERMSIG(*ex))
                                            : fmt::format("exited with {}", WEXITSTATUS(*ex));
      st.problem("image server died by itself: " + image_crash_reason);
      if (!make_image(backend)) break;
    }
    rss.push_back({t, rss_kib(::getpid())});
    image_rss.push_back({t, rss_kib(image->pid())});
    if (next_restart < restart_at.size() && t >= restart_at[next_restart]) {
      const int sig = next_restart % 2 == 0 ? SIGTERM : SIGKILL;
      ++st.restarts;
      auto ws = image->kill_now(sig);
      if (sig == SIGTERM && ws && *ws != 0)
        st.problem(
            fmt::format("image server did not exit cleanly on SIGTERM (wait status {})", *ws));
      std::this_thread::sleep_for(std::chrono::milliseconds(500 + rng() % 1500));
      if (!make_image(backend)) {
        st.problem("image server did not come back after a restart");
        break;
      }
      std::printf("soak: t=%.0f s: image server restarted (%s), pid %d\n", t,
                  sig == SIGTERM ? "SIGTERM" : "SIGKILL", image->pid());
      std::fflush(stdout);
      ++next_restart;
    }
    if (static_cast<long>(t) % 60 == 0) {
      std::printf("soak: t=%.0f s: %lu frames, rss %ld KiB (%s), %lu restarts\n", t,
                  static_cast<unsigned long>(st.frames.load()), rss.back().second,
                  memory_breakdown().c_str(), static_cast<unsigned long>(st.restarts.load()));
      std::fflush(stdout);
    }
  }

  // --- wind down ---
  g_stop = true;
  for (auto& w : workers) w.join();
  while (running.load() > 0) std::this_thread::sleep_for(20ms);
  const auto stop0 = Clock::now();
  control.stop();
  const double control_stop_s = seconds_since(stop0);
  auto image_exit = image->kill_now(SIGTERM);
  const bool image_clean = image_exit && *image_exit == 0;

  // Memory: mean over the 30 s after warm-up vs the last 30 s.
  auto window_mean = [](const std::vector<std::pair<double, long>>& v, double from, double to) {
    double sum = 0;
    int n = 0;
    for (auto& [t, k] : v)
      if (t >= from && t < to && k > 0) {
        sum += static_cast<double>(k);
        ++n;
      }
    return n ? sum / n : 0.0;
  };
  const double elapsed = seconds_since(t0);
  const double win = std::min(30.0, std::max(5.0, (total_s - warmup_s) / 4));
  const double base = window_mean(rss, warmup_s, warmup_s + win);
  const double end = window_mean(rss, total_s - win, total_s + 1);
  const double growth = base > 0 ? (end - base) / base * 100.0 : 0;
  // The image server restarts, so its memory is compared within its last life only.
  double img_from = restart_at.empty() ? warmup_s : std::max(warmup_s, restart_at.back() + 5);
  const double ibase = window_mean(image_rss, img_from, img_from + win);
  const double iend = window_mean(image_rss, total_s - win, total_s + 1);
  const double igrowth = ibase > 0 ? (iend - ibase) / ibase * 100.0 : 0;

  int task_total = 0;
  {
    std::lock_guard lk(st.m);
    for (auto& [n, m] : st.task_outcomes)
      for (auto& [s, c] : m) task_total += c;
  }
  const bool crash_ok = !image_crash;
  const bool deadlock_ok = !deadlock;
  // Both daemons count: the image server's own growth (within its last life) is a criterion too.
  const bool mem_ok = base > 0 && growth <= 5.0 && ibase > 0 && igrowth <= 5.0;
  const bool seq_ok = st.backwards == 0;
  const bool tasks_ok = st.unfinished_tasks.empty();
  const bool open_ok = st.misbehaving_left_open == 0;
  const bool shutdown_ok = image_clean && control_stop_s < 5;
  const bool all_ok =
      crash_ok && deadlock_ok && mem_ok && seq_ok && tasks_ok && open_ok && shutdown_ok;

  auto pf = [](bool b) { return b ? "PASS" : "FAIL"; };
  std::printf("\n=== semservo soak: %.1f min (%.0f s), seed %lu, %s backend %dx%d ===\n",
              elapsed / 60, elapsed, static_cast<unsigned long>(o.seed), backend.c_str(), o.width,
              o.height);
  std::printf("tasks: %s\n", plan.description.c_str());
  std::printf(
      "frames received by subscribers: %lu over %lu subscriptions (%lu disconnects); grabs %lu ok, "
      "%lu failed\n",
      static_cast<unsigned long>(st.frames.load()),
      static_cast<unsigned long>(st.subscriptions.load()),
      static_cast<unsigned long>(st.disconnects.load()),
      static_cast<unsigned long>(st.grabs.load()),
      static_cast<unsigned long>(st.grab_errors.load()));
  std::printf(
      "parameters: %lu set, %lu refused while a task held the imaging parameters, %lu invalid "
      "values refused "
      "with a reason, %lu errors\n",
      static_cast<unsigned long>(st.params_set.load()),
      static_cast<unsigned long>(st.params_held.load()),
      static_cast<unsigned long>(st.params_refused_as_expected.load()),
      static_cast<unsigned long>(st.param_errors.load()));
  std::printf(
      "misbehaving clients: %lu garbage, %lu oversized, %lu half-open, %lu slow readers; %lu "
      "closed by the server, %lu left open\n",
      static_cast<unsigned long>(st.garbage_conns.load()),
      static_cast<unsigned long>(st.oversized_conns.load()),
      static_cast<unsigned long>(st.half_open_conns.load()),
      static_cast<unsigned long>(st.slow_readers.load()),
      static_cast<unsigned long>(st.misbehaving_closed_by_server.load()),
      static_cast<unsigned long>(st.misbehaving_left_open.load()));
  std::printf(
      "image server restarts: %lu (control server reconnects %lu); frames dropped for slow "
      "subscribers %lu\n",
      static_cast<unsigned long>(st.restarts.load()),
      static_cast<unsigned long>(control.link().stats().reconnects),
      static_cast<unsigned long>(control.frames_dropped()));
  {
    std::lock_guard lk(st.m);
    std::printf("tasks run: %d", task_total);
    for (auto& [n, m] : st.task_outcomes) {
      std::printf("; %s:", n.c_str());
      for (auto& [s, c] : m) std::printf(" %d %s", c, s.c_str());
    }
    std::printf("\n");
    for (auto& [n, reasons] : st.failure_reasons) {
      std::vector<std::pair<int, std::string>> by_count;  // (count, first example)
      for (auto& [r, ce] : reasons) by_count.push_back(ce);
      std::sort(by_count.rbegin(), by_count.rend());
      std::printf("  %s failures by reason (alike but for their numbers; the first one of each):\n",
                  n.c_str());
      for (std::size_t i = 0; i < by_count.size() && i < 5; ++i)
        std::printf("    %d x %s\n", by_count[i].first, by_count[i].second.c_str());
      if (by_count.size() > 5) std::printf("    ... and %zu other reasons\n", by_count.size() - 5);
    }
  }
  std::printf("status checks: %lu, failed %lu, slowest %lu ms\n",
              static_cast<unsigned long>(st.status_checks.load()),
              static_cast<unsigned long>(st.status_failures.load()),
              static_cast<unsigned long>(st.max_status_ms.load()));
  std::printf("\npass criteria:\n");
  std::printf("  [%s] no crash (image server exits only when killed%s)\n", pf(crash_ok),
              image_crash ? (": " + image_crash_reason).c_str() : "");
  std::printf("  [%s] no deadlock (control server answered status every second; slowest %lu ms)\n",
              pf(deadlock_ok), static_cast<unsigned long>(st.max_status_ms.load()));
  std::printf(
      "  [%s] resident memory growth after warm-up <= 5%% for each daemon: control server + "
      "clients %.0f -> %.0f KiB (%+.2f%%); "
      "image server last run %.0f -> %.0f KiB (%+.2f%%)\n",
      pf(mem_ok), base, end, growth, ibase, iend, igrowth);
  std::printf(
      "  [%s] sequence numbers never backwards for a subscriber (%lu backwards, %lu repeated)\n",
      pf(seq_ok), static_cast<unsigned long>(st.backwards.load()),
      static_cast<unsigned long>(st.duplicates.load()));
  std::printf("  [%s] every task ended with a final status (%d ended, %zu without)\n", pf(tasks_ok),
              task_total, st.unfinished_tasks.size());
  std::printf("  [%s] every misbehaving connection was closed by the server\n", pf(open_ok));
  std::printf(
      "  [%s] clean shutdown (control server stopped in %.2f s, image server exit status %d)\n",
      pf(shutdown_ok), control_stop_s, image_exit ? *image_exit : -1);
  if (!st.problems.empty()) {
    std::printf("problems:\n");
    for (const auto& p : st.problems) std::printf("  - %s\n", p.c_str());
  }
  std::printf("\nsoak %s\n", all_ok ? "PASSED" : "FAILED");
  if (o.keep_runs) {
    std::printf("run directories kept in %s\n", (tmp / "runs").string().c_str());
  } else {
    std::error_code ec;
    fs::remove_all(tmp, ec);
  }
  return all_ok ? 0 : 1;
}

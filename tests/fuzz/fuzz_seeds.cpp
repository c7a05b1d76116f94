/// Writes the seed corpora of the fuzz targets: fuzz_seeds <tests/fuzz/corpus>. Seeds are small
/// valid inputs (framed messages of every kind a client sends, TOML configs, 8/16-bit PNG and
/// TIFF images, device replies) for the fuzzer to mutate. Run after protocol changes.
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include "fuzz_support.hpp"
#include "semservo/io/image_file.hpp"

namespace fs = std::filesystem;
using semservo::net::Envelope;

namespace {
void put(const fs::path& dir, const std::string& name, const std::string& bytes) {
  fs::create_directories(dir);
  std::ofstream(dir / name, std::ios::binary) << bytes;
}

std::string framed(const std::vector<Envelope>& envs) {
  std::string out;
  for (const auto& e : envs) {
    std::string b;
    e.SerializeToString(&b);
    std::string p(4, '\0');
    semservo::net::put_length_prefix(static_cast<std::uint32_t>(b.size()), p.data());
    out += p + b;
  }
  return out;
}

Envelope with_id(Envelope e, std::uint64_t id) {
  e.set_request_id(id);
  return e;
}

std::vector<std::vector<Envelope>> client_requests() {
  Envelope hello;
  hello.mutable_hello()->set_protocol_version(1);
  hello.mutable_hello()->set_min_protocol_version(1);
  hello.mutable_hello()->set_software("seed");
  hello.mutable_hello()->set_peer_kind("client");
  Envelope sub;
  sub.mutable_subscribe()->set_queue_depth(2);
  sub.mutable_subscribe()->set_decimate(3);
  Envelope unsub;
  unsub.mutable_unsubscribe();
  Envelope grab;
  grab.mutable_grab()->set_wait_new(true);
  grab.mutable_grab()->set_timeout_ms(50);
  Envelope grab_latest;
  grab_latest.mutable_grab();
  Envelope get_all;
  get_all.mutable_get_param()->set_name("all");
  Envelope get_mag;
  get_mag.mutable_get_param()->set_name("magnification");
  Envelope set_mag;
  set_mag.mutable_set_param()->set_name("magnification");
  set_mag.mutable_set_param()->mutable_value()->set_number(5000);
  Envelope set_bad;
  set_bad.mutable_set_param()->set_name("dwell_ns");
  set_bad.mutable_set_param()->mutable_value()->set_number(-1);
  Envelope set_text;
  set_text.mutable_set_param()->set_name("aperture_um");
  set_text.mutable_set_param()->mutable_value()->set_text("50");
  Envelope set_width;
  set_width.mutable_set_param()->set_name("width");
  set_width.mutable_set_param()->mutable_value()->set_integer(128);
  Envelope status;
  status.mutable_status_request();
  Envelope truth;
  truth.mutable_truth_request();
  Envelope hb;
  hb.mutable_heartbeat()->set_sent_ns(1);
  Envelope task;
  task.mutable_task_request()->set_task("quality-monitor");
  (*task.mutable_task_request()->mutable_params())["frames"].set_integer(2);
  (*task.mutable_task_request()->mutable_params())["timeout_ms"].set_integer(200);
  Envelope task_bad;
  task_bad.mutable_task_request()->set_task("quality-monitor");
  (*task_bad.mutable_task_request()->mutable_params())["frames"].set_text("many");
  Envelope task_unknown;
  task_unknown.mutable_task_request()->set_task("no-such-task");
  Envelope cancel;
  cancel.mutable_cancel_task();
  Envelope tstatus;
  tstatus.mutable_task_status_request();
  Envelope dev;
  dev.mutable_device_command()->set_device("stage");
  dev.mutable_device_command()->set_action("move");
  dev.mutable_device_command()->add_values(10);
  dev.mutable_device_command()->set_unit("um");
  Envelope dev_read;
  dev_read.mutable_device_command()->set_device("stage");
  dev_read.mutable_device_command()->set_action("read");
  Envelope stray;  // a message only servers send
  stray.mutable_server_status()->set_software("x");
  return {
      {with_id(status, 1)},
      {with_id(sub, 2), with_id(grab_latest, 3), with_id(unsub, 4)},
      {with_id(get_all, 5), with_id(get_mag, 6), with_id(set_mag, 7), with_id(set_bad, 8),
       with_id(set_text, 9)},
      {with_id(set_width, 10), with_id(grab, 11)},
      {with_id(truth, 12), with_id(hb, 0), with_id(stray, 13), with_id(hello, 14)},
      {with_id(task, 20), with_id(tstatus, 21), with_id(cancel, 22)},
      {with_id(task_bad, 23), with_id(task_unknown, 24)},
      {with_id(dev_read, 25), with_id(dev, 26)},
      {Envelope{}},
  };
}
}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: fuzz_seeds <corpus dir>\n");
    return 2;
  }
  const fs::path root = argv[1];
  const auto reqs = client_requests();

  // Daemon targets: structured chunks, and the same streams raw (hello included).
  for (const char* t : {"fuzz_image_server", "fuzz_control_server"}) {
    int i = 0;
    for (const auto& r : reqs) {
      put(root / t, "seed-" + std::to_string(i) + ".bin", semservo::fuzz::join_bodies(r));
      std::vector<Envelope> with_hello{reqs[4][3]};
      with_hello.insert(with_hello.end(), r.begin(), r.end());
      put(root / t, "raw-" + std::to_string(i) + ".bin", std::string(1, '\1') + framed(with_hello));
      ++i;
    }
  }

  // Framing: byte 0 = split-pattern length, then the pattern, then the stream.
  {
    int i = 0;
    for (const auto& r : reqs)
      put(root / "fuzz_framing", "seed-" + std::to_string(i++) + ".bin",
          std::string("\3\1\7\2", 4) + framed(r));
    Envelope f;
    f.set_request_id(9);
    f.mutable_frame()->mutable_header()->set_sequence(42);
    f.mutable_frame()->mutable_header()->set_width(4);
    f.mutable_frame()->mutable_header()->set_height(2);
    f.mutable_frame()->set_payload(std::string(8, '\x7f'));
    put(root / "fuzz_framing", "frame.bin", std::string("\0", 1) + framed({f, f}));
    put(root / "fuzz_framing", "oversized.bin", std::string("\0\xff\xff\xff\x7f", 5));
    // A 16x6 frame in three blocks of two rows, then the same blocks out of order.
    std::vector<Envelope> blocks(4);
    auto* st = blocks[0].mutable_frame_start();
    st->mutable_header()->set_sequence(7);
    st->mutable_header()->set_width(16);
    st->mutable_header()->set_height(6);
    st->mutable_header()->set_bit_depth(8);
    st->set_rows_per_block(2);
    for (int b = 0; b < 3; ++b) {
      auto* l = blocks[1 + b].mutable_frame_lines();
      l->set_sequence(7);
      l->set_first_row(static_cast<std::uint32_t>(2 * b));
      l->set_rows(2);
      l->set_payload(std::string(32, static_cast<char>('a' + b)));
    }
    put(root / "fuzz_framing", "blocks.bin", std::string("\0", 1) + framed(blocks));
    put(root / "fuzz_framing", "blocks-out-of-order.bin",
        std::string("\0", 1) + framed({blocks[0], blocks[2], blocks[1], blocks[3]}));
    put(root / "fuzz_framing", "truncated.bin", std::string("\1\5\x10\0\0\0\x0a\x02", 8));
  }

  // Config: the shared tables and both daemons' tables.
  put(root / "fuzz_config", "full.toml",
      "[auth]\ncredentials = \"keys.toml\"\nmax_failures = 5\nlockout_s = 10.0\n\n"
      "[client]\nserver = \"127.0.0.1:7002\"\n\n[runs]\ndir = \"runs\"\n\n"
      "[dashboard]\nlisten = \"\"\n\n[devices]\nstage = \"none\"\nstage_port = \"/dev/ttyUSB0\"\n\n"
      "[tasks.quality-monitor]\nframes = 10\nmin_snr_db = 6.5\nsave_frames = true\nmethod = "
      "\"median\"\n");
  put(root / "fuzz_config", "image_server.toml",
      "[image_server]\nlisten = \"127.0.0.1:7001\"\nbackend = \"synthetic\"\nreal_time = "
      "false\nbit_depth = 16\n"
      "seed = 3\nscan_mode = \"continuous\"\nmax_message_mib = 64\nqueue_depth = 4\nheartbeat_ms = "
      "1000\n"
      "idle_timeout_ms = 10000\nshutdown_deadline_ms = 2000\nlog_level = \"info\"\n\n"
      "[scan]\nwidth = 512\nheight = 512\nmagnification = 5000\ndwell_ns = 100\n");
  put(root / "fuzz_config", "control_server.toml",
      "[control_server]\nlisten = \"127.0.0.1:7002\"\nimage_server = "
      "\"127.0.0.1:7001\"\nqueue_depth = 4\n"
      "backoff_initial_ms = 100\nbackoff_max_ms = 5000\nrequest_timeout_ms = "
      "5000\nconnect_timeout_ms = 2000\n"
      "log_level = \"debug\"\n");
  put(root / "fuzz_config", "bad.toml",
      "[image_server]\nlisten = 7001\n[scan]\nfocus = \"near\"\n[nope]\nx = [1, 2, {a = 3}]\n");

  // Images: 8- and 16-bit PNG and TIFF, a float TIFF, and a semservo frame TIFF with its header.
  {
    const fs::path d = root / "fuzz_image_file";
    fs::create_directories(d);
    cv::Mat m8(12, 16, CV_8UC1), m16(12, 16, CV_16UC1), mf(8, 8, CV_32FC1);
    cv::randu(m8, 0, 255);
    cv::randu(m16, 0, 65535);
    cv::randu(mf, -1.0f, 1.0f);
    (void)semservo::io::write_tiff((d / "grey8.tif").string(), m8, 10.0);
    (void)semservo::io::write_tiff((d / "grey16.tif").string(), m16, 2.5);
    (void)semservo::io::write_float_tiff((d / "float.tif").string(), mf, 1.0, {{"unit", "um"}});
    semservo::core::Frame fr;
    fr.header.sequence = 7;
    fr.header.width = 16;
    fr.header.height = 12;
    fr.header.pixel_size_nm = 4.2;
    fr.image = m16;
    fr.header.bit_depth = 16;
    (void)semservo::io::write_frame_tiff((d / "frame16.tif").string(), fr);
    std::vector<uchar> png;
    cv::imencode(".png", m8, png);
    std::ofstream(d / "grey8.png", std::ios::binary)
        .write(reinterpret_cast<const char*>(png.data()), png.size());
    cv::imencode(".png", m16, png);
    std::ofstream(d / "grey16.png", std::ios::binary)
        .write(reinterpret_cast<const char*>(png.data()), png.size());
  }

  // Serial drivers (FuzzedDataProvider inputs): replies the devices really send, up front.
  put(root / "fuzz_nv40", "replies.bin",
      std::string("ERROR,\"OK. No error.\"\rrk,0,10.000\raw,1.0,2.0,3.0\rERROR,\"Actuator not "
                  "connected\"\r") +
          std::string(64, '\x05'));
  put(root / "fuzz_nv40", "prompt.bin",
      std::string("\r\nNV40/3>rk,1,-20.000\r\n", 21) + std::string(48, '\x23'));
  put(root / "fuzz_mm3a", "replies.bin",
      std::string(
          "MM3A version 2.1\r\nA 0 B 0 C 0\r\nA 100 B -5 C 0\r\nerror: unknown command\r\n") +
          std::string(64, '\x11'));
  put(root / "fuzz_mm3a", "counters.bin", std::string("A 9 B 8 C 7\r\n") + std::string(40, '\x42'));
  std::printf("seed corpora written under %s\n", root.c_str());
  return 0;
}

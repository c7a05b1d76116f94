#include <catch2/catch.hpp>

#include <cstring>

#include "semservo/net/convert.hpp"
#include "semservo/net/endpoint.hpp"
#include "semservo/net/framing.hpp"

using namespace semservo;
using net::Envelope;
using net::FrameDecoder;

namespace {
Envelope status_msg(std::uint64_t id, const std::string& reason) {
  return net::make_status(v1::INVALID_ARGUMENT, reason, id);
}
std::string wire(const Envelope& e) {
  auto w = net::encode(e);
  REQUIRE(w.ok());
  return (*w)->flatten();
}
std::string prefix(std::uint32_t n) {
  std::string s(4, '\0');
  net::put_length_prefix(n, s.data());
  return s;
}
}  // namespace

TEST_CASE("length prefix is 4 bytes little-endian", "[unit][net]") {
  auto p = prefix(0x01020304u);
  CHECK(static_cast<unsigned char>(p[0]) == 0x04);
  CHECK(static_cast<unsigned char>(p[3]) == 0x01);
  CHECK(net::get_length_prefix(p.data()) == 0x01020304u);
  const std::string w = wire(status_msg(5, "x"));
  CHECK(net::get_length_prefix(w.data()) == w.size() - 4);
}

TEST_CASE("a message split into single bytes decodes once, at its last byte", "[unit][net]") {
  const std::string w = wire(status_msg(42, "split me"));
  FrameDecoder d;
  for (std::size_t i = 0; i < w.size(); ++i) {
    auto r = d.next();
    REQUIRE(r.ok());
    CHECK_FALSE(r->has_value());
    d.feed(&w[i], 1);
  }
  auto r = d.next();
  REQUIRE(r.ok());
  REQUIRE(r->has_value());
  CHECK((*r)->request_id() == 42);
  CHECK((*r)->status().reason() == "split me");
  CHECK_FALSE(d.mid_message());
}

TEST_CASE("coalesced messages in one read all decode, in order", "[unit][net]") {
  std::string all;
  for (int i = 1; i <= 5; ++i)
    all += wire(status_msg(i, std::string(static_cast<std::size_t>(i) * 100, 'a')));
  // Plus half of a sixth.
  const std::string sixth = wire(status_msg(6, "six"));
  all += sixth.substr(0, 5);
  FrameDecoder d;
  d.feed(all.data(), all.size());
  for (int i = 1; i <= 5; ++i) {
    auto r = d.next();
    REQUIRE(r.ok());
    REQUIRE(r->has_value());
    CHECK((*r)->request_id() == static_cast<std::uint64_t>(i));
  }
  auto r = d.next();
  REQUIRE(r.ok());
  CHECK_FALSE(r->has_value());
  CHECK(d.mid_message());
  d.feed(sixth.data() + 5, sixth.size() - 5);
  r = d.next();
  REQUIRE(r.ok());
  REQUIRE(r->has_value());
  CHECK((*r)->status().reason() == "six");
}

TEST_CASE("the zero-copy receive path (prepare/commit) decodes like feed", "[unit][net]") {
  const std::string a =
      wire(status_msg(1, std::string(200000, 'b')));  // bigger than one 64 KiB chunk
  const std::string b = wire(status_msg(2, "small"));
  const std::string all = a + b;
  FrameDecoder d;
  std::size_t off = 0;
  int got = 0;
  while (off < all.size()) {
    std::size_t room = 0;
    char* p = d.prepare(room);
    REQUIRE(room > 0);
    const std::size_t n =
        std::min<std::size_t>(room, std::min<std::size_t>(all.size() - off, 7777));
    std::memcpy(p, all.data() + off, n);
    d.commit(n);
    off += n;
    for (;;) {
      auto r = d.next();
      REQUIRE(r.ok());
      if (!r->has_value()) break;
      ++got;
      CHECK((*r)->request_id() == static_cast<std::uint64_t>(got));
    }
  }
  CHECK(got == 2);
}

TEST_CASE("an oversized length is rejected from the prefix alone, before any body arrives",
          "[unit][net]") {
  FrameDecoder d(1024);
  const std::string p = prefix(1025);
  d.feed(p.data(), p.size());
  auto r = d.next();
  REQUIRE_FALSE(r.ok());
  CHECK(r.error().code == core::make_error_code(core::Errc::protocol_error));
  CHECK_THAT(r.error().message(), Catch::Contains("1025") && Catch::Contains("1024"));
  // The decoder stays failed: the connection must close.
  const std::string ok = wire(status_msg(1, "late"));
  d.feed(ok.data(), ok.size());
  CHECK_FALSE(d.next().ok());
  // A huge length (4 GiB - 1) with the default limit: rejected, and room stays one small chunk.
  FrameDecoder big;
  const std::string h = prefix(0xffffffffu);
  std::size_t room = 0;
  std::memcpy(big.prepare(room), h.data(), 4);
  big.commit(4);
  CHECK_FALSE(big.next().ok());
  big.prepare(room);
  CHECK(room <= 128 * 1024);
}

TEST_CASE("a body that is not an Envelope is a protocol error", "[unit][net]") {
  FrameDecoder d;
  std::string junk = prefix(6) + std::string("\xff\xff\xff\xff\xff\xff", 6);
  d.feed(junk.data(), junk.size());
  auto r = d.next();
  REQUIRE_FALSE(r.ok());
  CHECK_THAT(r.error().message(), Catch::Contains("unparsable"));
}

TEST_CASE("a stream ending inside a message reports truncation", "[unit][net]") {
  const std::string w = wire(status_msg(3, "cut short"));
  FrameDecoder d;
  CHECK_FALSE(d.end_of_stream());  // clean close between messages is fine
  d.feed(w.data(), 2);
  CHECK_THAT(d.end_of_stream().message(), Catch::Contains("length prefix"));
  d.feed(w.data() + 2, 6);
  REQUIRE(d.next().ok());
  auto st = d.end_of_stream();
  REQUIRE(st);
  CHECK_THAT(st.message(), Catch::Contains("inside a message"));
}

TEST_CASE("an empty body is a valid (empty) envelope", "[unit][net]") {
  FrameDecoder d;
  const std::string p = prefix(0);
  d.feed(p.data(), 4);
  auto r = d.next();
  REQUIRE(r.ok());
  REQUIRE(r->has_value());
  CHECK((*r)->body_case() == Envelope::BODY_NOT_SET);
}

TEST_CASE("encode refuses a message over the limit", "[unit][net]") {
  auto big = status_msg(1, std::string(2000, 'x'));
  auto w = net::encode(big, 1000);
  REQUIRE_FALSE(w.ok());
  CHECK_THAT(w.error().message(), Catch::Contains("limit of 1000"));
}

TEST_CASE("encode_frame writes exactly what protobuf writes, without copying pixels",
          "[unit][net]") {
  for (int bits : {8, 16}) {
    for (std::uint64_t id : {std::uint64_t{0}, std::uint64_t{7}, std::uint64_t{1} << 40}) {
      auto f = std::make_shared<core::Frame>();
      f->header.sequence = 99;
      f->header.width = 33;
      f->header.height = 17;
      f->header.bit_depth = bits;
      f->header.pixel_size_nm = 4.25;
      f->header.settings_generation = 3;
      f->image = cv::Mat(17, 33, bits == 8 ? CV_8UC1 : CV_16UC1);
      cv::randu(f->image, 0, bits == 8 ? 255 : 65535);
      core::FramePtr fp = f;
      auto w = net::encode_frame(fp, id);
      REQUIRE(w.ok());
      CHECK((*w)->tail == reinterpret_cast<const char*>(f->image.data));

      Envelope e;
      e.set_request_id(id);
      net::frame_to_proto(*f, *e.mutable_frame());
      std::string expect =
          prefix(static_cast<std::uint32_t>(e.ByteSizeLong())) + e.SerializeAsString();
      CHECK((*w)->flatten() == expect);

      FrameDecoder d;
      const std::string s = (*w)->flatten();
      d.feed(s.data(), s.size());
      auto r = d.next();
      REQUIRE(r.ok());
      REQUIRE(r->has_value());
      // The single-copy path for streamed frames agrees with the protobuf parse.
      auto fast = net::decode_pushed_frame(s.data() + 4, s.size() - 4);
      REQUIRE(fast.ok());
      CHECK(fast->has_value() == (id == 0));
      if (id == 0) {
        CHECK((**fast)->header.sequence == 99);
        CHECK((**fast)->header.settings_generation == 3);
        CHECK(cv::norm((**fast)->image, f->image, cv::NORM_INF) == 0);
      }
      auto back = net::frame_from_proto((*r)->frame());
      REQUIRE(back.ok());
      CHECK((*back)->header.sequence == 99);
      CHECK((*back)->header.pixel_size_nm == 4.25);
      CHECK(cv::norm((*back)->image, f->image, cv::NORM_INF) == 0);
    }
  }
}

TEST_CASE("the streamed-frame fast path leaves other messages to the parser and refuses bad frames",
          "[unit][net]") {
  const std::string st = wire(status_msg(0, "not a frame"));
  auto r = net::decode_pushed_frame(st.data() + 4, st.size() - 4);
  REQUIRE(r.ok());
  CHECK_FALSE(r->has_value());
  Envelope e;
  e.mutable_frame()->mutable_header()->set_width(4);
  e.mutable_frame()->mutable_header()->set_height(4);
  e.mutable_frame()->mutable_header()->set_bit_depth(8);
  e.mutable_frame()->set_payload(std::string(15, 'x'));
  const std::string b = e.SerializeAsString();
  auto bad = net::decode_pushed_frame(b.data(), b.size());
  REQUIRE_FALSE(bad.ok());
  CHECK_THAT(bad.error().message(), Catch::Contains("15 bytes") && Catch::Contains("needs 16"));
  const std::string junk(12, '\xb2');
  CHECK(net::decode_pushed_frame(junk.data(), junk.size()).ok());
}

TEST_CASE("frames with inconsistent sizes are refused with the numbers", "[unit][net]") {
  v1::Frame f;
  f.mutable_header()->set_width(10);
  f.mutable_header()->set_height(10);
  f.mutable_header()->set_bit_depth(16);
  f.set_payload(std::string(100, '\0'));
  auto r = net::frame_from_proto(f);
  REQUIRE_FALSE(r.ok());
  CHECK_THAT(r.error().message(), Catch::Contains("100 bytes") && Catch::Contains("200"));
  f.mutable_header()->set_bit_depth(12);
  CHECK_THAT(net::frame_from_proto(f).error().message(), Catch::Contains("bit depth 12"));
}

TEST_CASE("endpoints parse HOST:PORT and name bad input", "[unit][net]") {
  auto e = net::parse_endpoint("10.0.0.5:7001");
  REQUIRE(e.ok());
  CHECK(e->host == "10.0.0.5");
  CHECK(e->port == 7001);
  CHECK(net::parse_endpoint(":0")->host == "127.0.0.1");
  CHECK(net::parse_endpoint("[::1]:80")->host == "::1");
  CHECK_THAT(net::parse_endpoint("localhost").error().message(), Catch::Contains("'localhost'"));
  CHECK_FALSE(net::parse_endpoint("h:70000").ok());
  CHECK_FALSE(net::parse_endpoint("h:12x").ok());
}

TEST_CASE("every frame header field survives the wire", "[unit][net]") {
  // Every field of the wire header gets its own non-default value through reflection, so a
  // field added to frame.proto but not to to_proto/from_proto fails here.
  v1::FrameHeader in;
  const auto* d = in.GetDescriptor();
  const auto* r = in.GetReflection();
  using FD = google::protobuf::FieldDescriptor;
  for (int i = 0; i < d->field_count(); ++i) {
    const auto* f = d->field(i);
    const int v = 3 + i;
    switch (f->cpp_type()) {
      case FD::CPPTYPE_DOUBLE:
        r->SetDouble(&in, f, v + 0.25);
        break;
      case FD::CPPTYPE_UINT32:
        r->SetUInt32(&in, f, f->name() == "bit_depth" ? 16 : v);
        break;
      case FD::CPPTYPE_UINT64:
        r->SetUInt64(&in, f, v);
        break;
      case FD::CPPTYPE_INT32:
        r->SetInt32(&in, f, -v);
        break;
      case FD::CPPTYPE_INT64:
        r->SetInt64(&in, f, -v);
        break;
      case FD::CPPTYPE_MESSAGE: {
        auto* m = r->MutableMessage(&in, f);
        for (int k = 0; k < m->GetDescriptor()->field_count(); ++k)
          m->GetReflection()->SetDouble(m, m->GetDescriptor()->field(k), v + k + 0.5);
        break;
      }
      default:
        FAIL("frame header field " << f->name() << " has a type this test does not set");
    }
  }
  v1::FrameHeader out;
  net::to_proto(net::from_proto(in), out);
  for (int i = 0; i < d->field_count(); ++i) {
    INFO(d->field(i)->name());
    CHECK(r->HasField(out, d->field(i)));
  }
  CHECK(out.SerializeAsString() == in.SerializeAsString());
}

namespace {
core::FramePtr ramp_frame(int w, int h, int bits, std::uint64_t seq) {
  auto f = std::make_shared<core::Frame>();
  f->header.sequence = seq;
  f->header.width = w;
  f->header.height = h;
  f->header.bit_depth = bits;
  f->header.dwell_ns = 360;
  f->image.create(h, w, bits == 16 ? CV_16UC1 : CV_8UC1);
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x) {
      if (bits == 16)
        f->image.at<std::uint16_t>(y, x) = static_cast<std::uint16_t>(x * 7 + y * 131 + seq);
      else
        f->image.at<std::uint8_t>(y, x) = static_cast<std::uint8_t>(x * 7 + y * 13 + seq);
    }
  return f;
}

/// The bodies (no length prefix) of a message and the blocks that follow it.
std::vector<std::string> bodies(const net::WireMessage& m) {
  std::vector<std::string> out{m.flatten().substr(4)};
  for (const auto& b : m.then) out.push_back(b->flatten().substr(4));
  return out;
}

core::Result<std::optional<net::FrameAssembler::Complete>> feed_all(
    net::FrameAssembler& a, const std::vector<std::string>& parts) {
  core::Result<std::optional<net::FrameAssembler::Complete>> r =
      std::optional<net::FrameAssembler::Complete>{};
  for (const auto& p : parts) {
    REQUIRE(net::FrameAssembler::is_part(p.data(), p.size()));
    r = a.feed(p.data(), p.size());
    if (!r || *r) return r;
  }
  return r;
}
}  // namespace

TEST_CASE(
    "a frame over the message limit is sent in line blocks, each within it, and reassembles "
    "exactly",
    "[unit][net]") {
  constexpr std::size_t kLimit = 256 * 1024;
  auto f = ramp_frame(1000, 300, 16, 77);  // 600 kB of pixels
  auto w = net::encode_frame(f, 12, kLimit);
  REQUIRE(w.ok());
  const auto& m = **w;
  REQUIRE(m.then.size() >= 3);
  CHECK(m.size() < 1024);  // FrameStart: the header only
  std::size_t pixels = 0;
  for (const auto& b : m.then) {
    CHECK(b->size() - 4 <= kLimit);
    CHECK(b->tail >= reinterpret_cast<const char*>(f->image.data));  // rows referenced, not copied
    pixels += b->tail_size;
  }
  CHECK(pixels == 1000u * 300u * 2u);
  // Each body is a valid Envelope a generic parser reads too.
  auto first = net::parse_envelope(m.flatten().data() + 4, m.size() - 4);
  REQUIRE(first.ok());
  REQUIRE(first->body_case() == Envelope::kFrameStart);
  CHECK(first->request_id() == 12);
  CHECK(first->frame_start().header().sequence() == 77);
  auto block = net::parse_envelope(m.then[1]->flatten().data() + 4, m.then[1]->size() - 4);
  REQUIRE(block.ok());
  REQUIRE(block->body_case() == Envelope::kFrameLines);
  CHECK(block->frame_lines().first_row() == first->frame_start().rows_per_block());

  net::FrameAssembler a;
  auto done = feed_all(a, bodies(m));
  REQUIRE(done.ok());
  REQUIRE(done->has_value());
  CHECK((*done)->request_id == 12);
  const auto& g = *(*done)->frame;
  CHECK(g.header.sequence == 77);
  CHECK(g.header.dwell_ns == 360);
  REQUIRE(g.image.type() == CV_16UC1);
  CHECK(cv::norm(g.image, f->image, cv::NORM_INF) == 0);
  CHECK_FALSE(a.in_progress());
  CHECK_FALSE(a.end_of_stream());
  // A frame within the limit stays one message.
  auto small = net::encode_frame(ramp_frame(100, 100, 8, 1), 0, kLimit);
  REQUIRE(small.ok());
  CHECK((*small)->then.empty());
}

TEST_CASE(
    "malformed, out-of-order and truncated block sequences are refused naming the frame and rows",
    "[unit][net]") {
  auto f = ramp_frame(512, 64, 8, 5);
  auto w = net::encode_frame(f, 0, 9000);  // 17 rows per block: 4 blocks
  REQUIRE(w.ok());
  const auto parts = bodies(**w);
  REQUIRE(parts.size() == 5);
  auto expect_error = [](net::FrameAssembler& a, const std::string& p, const char* words) {
    auto r = a.feed(p.data(), p.size());
    REQUIRE_FALSE(r.ok());
    CHECK(r.error().code == core::make_error_code(core::Errc::protocol_error));
    CHECK_THAT(r.error().message(), Catch::Contains(words));
    CHECK_FALSE(a.in_progress());  // the partial frame is dropped
  };
  SECTION("a block without its start") {
    net::FrameAssembler a;
    expect_error(a, parts[1], "without its frame_start");
  }
  SECTION("a missing block") {
    net::FrameAssembler a;
    REQUIRE(a.feed(parts[0].data(), parts[0].size()).ok());
    REQUIRE(a.feed(parts[1].data(), parts[1].size()).ok());
    expect_error(a, parts[3], "block at row 34 where row 17 was due");
  }
  SECTION("a block of another frame") {
    auto other = net::encode_frame(ramp_frame(512, 64, 8, 6), 0, 9000);
    REQUIRE(other.ok());
    net::FrameAssembler a;
    REQUIRE(a.feed(parts[0].data(), parts[0].size()).ok());
    const auto o = bodies(**other);
    expect_error(a, o[1], "frame_lines for frame 6 inside frame 5");
  }
  SECTION("a new start before the frame is complete") {
    net::FrameAssembler a;
    REQUIRE(a.feed(parts[0].data(), parts[0].size()).ok());
    REQUIRE(a.feed(parts[1].data(), parts[1].size()).ok());
    expect_error(a, parts[0], "while frame 5 is incomplete (row 17 of 64");
  }
  SECTION("a block whose payload does not match its rows") {
    Envelope e;
    e.mutable_frame_lines()->set_sequence(5);
    e.mutable_frame_lines()->set_first_row(0);
    e.mutable_frame_lines()->set_rows(17);
    e.mutable_frame_lines()->set_payload(std::string(100, 'x'));
    net::FrameAssembler a;
    REQUIRE(a.feed(parts[0].data(), parts[0].size()).ok());
    expect_error(a, e.SerializeAsString(), "has 100 bytes");
  }
  SECTION("rows past the frame's end") {
    Envelope e;
    e.mutable_frame_lines()->set_sequence(5);
    e.mutable_frame_lines()->set_first_row(0);
    e.mutable_frame_lines()->set_rows(65);
    e.mutable_frame_lines()->set_payload(std::string(65 * 512, 'x'));
    net::FrameAssembler a;
    REQUIRE(a.feed(parts[0].data(), parts[0].size()).ok());
    expect_error(a, e.SerializeAsString(), "outside the frame's 64 rows");
  }
  SECTION("a frame over the reassembly limit is refused at its start, before allocating") {
    net::FrameAssembler a(16 * 1024);
    expect_error(a, parts[0], "over the reassembly limit of 16384 bytes");
  }
  SECTION("a stream that ends inside a frame") {
    net::FrameAssembler a;
    for (int i = 0; i < 3; ++i) REQUIRE(a.feed(parts[i].data(), parts[i].size()).ok());
    CHECK(a.in_progress());
    auto st = a.end_of_stream();
    REQUIRE(st);
    CHECK_THAT(st.message(), Catch::Contains("inside frame 5 (row 34 of 64"));
  }
  SECTION("other messages are not parts") {
    const std::string s = wire(status_msg(3, "x")).substr(4);
    CHECK_FALSE(net::FrameAssembler::is_part(s.data(), s.size()));
    auto fr = net::encode_frame(f, 0);
    REQUIRE(fr.ok());
    const std::string b = (*fr)->flatten().substr(4);
    CHECK_FALSE(net::FrameAssembler::is_part(b.data(), b.size()));
  }
}

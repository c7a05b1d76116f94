/// Fuzzes the wire decoder (net::FrameDecoder): arbitrary bytes fed in arbitrary pieces, through
/// both the copying feed() and the zero-copy prepare()/commit() paths. Invariants checked:
/// nothing crashes or over-allocates; both paths and a one-shot feed agree message for message;
/// an error is sticky; every decoded Envelope re-encodes to bytes that decode to the same thing;
/// line blocks of large frames reassemble within the limit or are refused.
#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include <google/protobuf/io/coded_stream.h>
#include <google/protobuf/io/zero_copy_stream_impl_lite.h>

#include "semservo/net/convert.hpp"
#include "semservo/net/framing.hpp"

namespace {
using semservo::net::Envelope;
using semservo::net::FrameDecoder;

// Small limit so oversized-length handling is reached with small inputs.
constexpr std::size_t kMaxBytes = 4096;

struct Outcome {
  std::vector<std::string> bodies;  ///< decoded envelopes, canonical bytes
  bool failed = false;
};

void check(bool ok, const char* what) {
  if (!ok) {
    std::fprintf(stderr, "fuzz_framing invariant violated: %s\n", what);
    std::abort();
  }
}

/// Deterministic bytes (map entries sorted), so equal messages compare equal.
std::string canonical(const Envelope& e) {
  std::string s;
  {
    google::protobuf::io::StringOutputStream sos(&s);
    google::protobuf::io::CodedOutputStream cos(&sos);
    cos.SetSerializationDeterministic(true);
    e.SerializeToCodedStream(&cos);
  }
  return s;
}

void drain(FrameDecoder& d, Outcome& out) {
  while (!out.failed) {
    auto r = d.next();
    if (!r) {
      out.failed = true;
      // Sticky: once failed, the decoder keeps failing.
      check(!d.next().ok(), "decoder recovered after an error");
      return;
    }
    if (!r->has_value()) return;
    out.bodies.push_back(canonical(**r));
  }
}

/// Split sizes come from the first bytes of the input (1..64 per piece, cycling).
Outcome decode_split(const std::uint8_t* data, std::size_t n, const std::uint8_t* splits,
                     std::size_t nsplits, bool zero_copy) {
  FrameDecoder d(kMaxBytes);
  Outcome out;
  std::size_t pos = 0, k = 0;
  while (pos < n && !out.failed) {
    std::size_t piece = nsplits ? 1 + splits[k++ % nsplits] % 64 : n;
    piece = std::min(piece, n - pos);
    if (zero_copy) {
      std::size_t room = 0;
      char* p = d.prepare(room);
      check(p != nullptr && room > 0, "prepare gave no room");
      piece = std::min(piece, room);
      std::memcpy(p, data + pos, piece);
      d.commit(piece);
    } else {
      d.feed(reinterpret_cast<const char*>(data + pos), piece);
    }
    pos += piece;
    drain(d, out);
  }
  if (!out.failed) (void)d.end_of_stream();
  return out;
}
}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  // Byte 0: how many following bytes describe the split pattern (0..7).
  const std::size_t nsplits = size ? std::min<std::size_t>(data[0] % 8, size - 1) : 0;
  const std::uint8_t* splits = data + (size ? 1 : 0);
  const std::size_t head = size ? 1 + nsplits : 0;
  const std::uint8_t* body = data + head;
  const std::size_t n = size - head;

  Outcome whole = decode_split(body, n, nullptr, 0, false);
  Outcome fed = decode_split(body, n, splits, nsplits, false);
  Outcome zc = decode_split(body, n, splits, nsplits, true);
  check(whole.failed == fed.failed && whole.bodies == fed.bodies,
        "split feed() disagrees with one-shot feed()");
  check(whole.failed == zc.failed && whole.bodies == zc.bodies,
        "prepare()/commit() disagrees with feed()");

  // Line blocks of large frames: whatever the order, the assembler answers with a frame whose
  // image matches its header, or an error, and its memory stays within its limit.
  {
    semservo::net::FrameAssembler a(kMaxBytes);
    for (const auto& b : whole.bodies) {
      if (!semservo::net::FrameAssembler::is_part(b.data(), b.size())) continue;
      auto r = a.feed(b.data(), b.size());
      if (r && *r) {
        const auto& f = *(*r)->frame;
        check(f.image.rows == f.header.height && f.image.cols == f.header.width,
              "reassembled frame size");
        check(f.image.total() * f.image.elemSize() <= kMaxBytes,
              "reassembled frame over the limit");
      }
    }
    (void)a.end_of_stream();
  }

  // Round trip: what we decoded re-encodes and decodes to the same messages.
  for (const auto& b : whole.bodies) {
    Envelope e;
    check(e.ParseFromString(b), "re-parse of a decoded envelope failed");
    auto w = semservo::net::encode(e, kMaxBytes);
    if (!w)
      continue;  // re-encoding may legitimately exceed the limit (unknown fields dropped or not)
    const std::string flat = (*w)->flatten();
    FrameDecoder d(kMaxBytes);
    d.feed(flat.data(), flat.size());
    auto r = d.next();
    check(r.ok() && r->has_value(), "re-encoded envelope does not decode");
    check(canonical(**r) == b, "round trip changed the envelope");
  }
  return 0;
}

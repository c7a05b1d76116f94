#pragma once
/// Wire framing: every message is `[u32 little-endian length][semservo.v1.Envelope bytes]`.
/// The decoder is a pure byte-stream state machine (no I/O), so split and coalesced reads,
/// oversized lengths and unparsable bodies are unit-testable without sockets.
#include <cstddef>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "semservo/core/error.hpp"
#include "semservo/core/frame.hpp"
#include "semservo/v1/envelope.pb.h"

namespace semservo::net {

using Envelope = semservo::v1::Envelope;

/// Default limit on one message body (the Envelope bytes, not counting the 4-byte prefix).
inline constexpr std::size_t kDefaultMaxMessageBytes = 64u * 1024u * 1024u;
/// Size of the length prefix.
inline constexpr std::size_t kLengthPrefixBytes = 4;

/// Writes `n` as 4 little-endian bytes at `out`.
void put_length_prefix(std::uint32_t n, char* out) noexcept;
/// Reads 4 little-endian bytes.
std::uint32_t get_length_prefix(const char* in) noexcept;

/// An encoded message ready for a gather write: `head` (length prefix and the leading
/// protobuf bytes) followed by `tail_size` bytes at `tail` (a frame's pixels, written without
/// copying). `owner` keeps `tail` alive. Shared between every subscriber of one frame.
struct WireMessage {
  std::string head;
  const char* tail = nullptr;
  std::size_t tail_size = 0;
  std::shared_ptr<const void> owner;
  /// Messages written right after this one, in order, before anything else of its lane: the
  /// line blocks of a frame over the message limit (this message is its FrameStart).
  std::vector<std::shared_ptr<const WireMessage>> then;
  std::size_t size() const noexcept { return head.size() + tail_size; }
  /// Bytes of this message and every one in `then`.
  std::size_t total_size() const noexcept {
    std::size_t n = size();
    for (const auto& m : then) n += m->size();
    return n;
  }
  /// Contiguous copy of the whole message (tests, small messages).
  std::string flatten() const;
};
using WirePtr = std::shared_ptr<const WireMessage>;

/// Serializes an envelope with its length prefix. Fails (invalid_argument) when the body would
/// exceed `max_bytes`.
core::Result<WirePtr> encode(const Envelope& env, std::size_t max_bytes = kDefaultMaxMessageBytes);

/// Encodes `Envelope{request_id, frame{header, payload}}` from a core frame without copying
/// the pixels: the payload bytes are referenced from `frame->image` (must be continuous).
/// The bytes on the wire are exactly what protobuf would produce for the same message.
/// A frame whose message would exceed `max_bytes` becomes a FrameStart message whose `then`
/// holds FrameLines blocks of at most kFrameBlockBytes of pixels each (never over max_bytes),
/// also referencing the pixels in place.
core::Result<WirePtr> encode_frame(const core::FramePtr& frame, std::uint64_t request_id = 0,
                                   std::size_t max_bytes = kDefaultMaxMessageBytes);
/// Pixels per line block of a frame sent in blocks: small enough that replies and heartbeats
/// queued behind a block wait milliseconds, large enough that the per-message cost is nil.
inline constexpr std::size_t kFrameBlockBytes = 4u << 20;
/// Default limit on a frame reassembled from blocks: a 16384 x 16384 16-bit frame (512 MiB)
/// twice over.
inline constexpr std::size_t kDefaultMaxFrameBytes = std::size_t{1} << 30;

/// Incremental decoder for a byte stream. Feed whatever arrived (any split, any coalescing),
/// then call next() until it returns an empty optional. After an error the decoder stays
/// failed: the connection must be closed.
class FrameDecoder {
 public:
  explicit FrameDecoder(std::size_t max_bytes = kDefaultMaxMessageBytes) : max_bytes_(max_bytes) {}

  /// Appends received bytes (copying them). Never allocates for an oversized message.
  void feed(const char* data, std::size_t n);
  /// Zero-copy receive: room for at least the bytes the current message still needs (or a
  /// 64 KiB chunk between messages); read into it and then commit() what arrived.
  char* prepare(std::size_t& room);
  void commit(std::size_t n) noexcept { end_ += n; }
  /// Next complete message; empty optional when more bytes are needed; an Error
  /// (protocol_error) for an oversized length or an unparsable body.
  core::Result<std::optional<Envelope>> next();
  /// Like next() without parsing: true and the body's bytes (valid until the next prepare()
  /// or feed()) when a message is complete; false when more bytes are needed.
  core::Result<bool> next_raw(const char** body, std::size_t* n);
  /// True when a partial message is buffered (a close now means a truncated message).
  bool mid_message() const noexcept { return end_ > pos_ || have_length_; }
  /// Bytes the decoder wants before it can make progress (the rest of the prefix or body).
  std::size_t wanted() const noexcept;
  std::size_t max_bytes() const noexcept { return max_bytes_; }
  /// The error for a stream that ends now: truncated if mid_message(), else ok.
  core::Status end_of_stream() const;

 private:
  std::size_t max_bytes_;
  std::unique_ptr<char[]> buf_;  ///< bytes [pos_, end_) are received but not yet consumed
  std::size_t cap_ = 0;
  std::size_t pos_ = 0;
  std::size_t end_ = 0;
  bool have_length_ = false;
  std::uint32_t length_ = 0;
  core::Error failed_;
};

/// Parses one body (without prefix); protocol_error naming the size when it is not an Envelope.
core::Result<Envelope> parse_envelope(const char* data, std::size_t n);

}  // namespace semservo::net

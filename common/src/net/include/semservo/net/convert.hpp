#pragma once
/// Conversions between core types and the wire protocol, and Status helpers.
#include <cstdint>
#include <optional>
#include <string>
#include <system_error>

#include "semservo/core/error.hpp"
#include "semservo/core/frame.hpp"
#include "semservo/net/framing.hpp"
#include "semservo/v1/task.pb.h"

namespace semservo::net {

namespace pb = semservo::v1;

void to_proto(const core::FrameHeader& h, pb::FrameHeader& out);
core::FrameHeader from_proto(const pb::FrameHeader& h);

/// Rebuilds a frame from the wire, checking size, bit depth and payload length.
core::Result<core::FramePtr> frame_from_proto(const pb::Frame& f);
/// Fast path for streamed frames: when `body` is exactly Envelope{frame} with request_id 0,
/// decodes it with a single copy of the pixels into the frame's image; an empty optional for any
/// other message (parse it normally); an error for a malformed frame.
core::Result<std::optional<core::FramePtr>> decode_pushed_frame(const char* body, std::size_t n);
/// Reassembles frames sent in blocks (FrameStart, then FrameLines in row order; frame.proto):
/// each block's rows are copied once, straight into the frame's image. One frame at a time, of
/// at most `max_frame_bytes`: memory is bounded by that one frame. Any message out of place
/// (a block without its start or of another frame, rows out of order, a payload of the wrong
/// size, a start while a frame is incomplete) is a protocol_error naming the frame and rows,
/// and drops the partial frame. Pure (no I/O); not thread-safe.
class FrameAssembler {
 public:
  explicit FrameAssembler(std::size_t max_frame_bytes = kDefaultMaxFrameBytes)
      : max_bytes_(max_bytes_init(max_frame_bytes)) {}
  struct Complete {
    std::uint64_t request_id = 0;
    core::FramePtr frame;
  };
  /// True when `body` (one message without its length prefix) is a frame_start or frame_lines
  /// envelope, which feed() takes.
  static bool is_part(const char* body, std::size_t n);
  /// The completed frame at its last block; an empty optional while blocks are missing.
  core::Result<std::optional<Complete>> feed(const char* body, std::size_t n);
  /// True while a frame is partly received.
  bool in_progress() const noexcept { return frame_ != nullptr; }
  /// For a stream ending now: protocol_error naming the incomplete frame, else ok.
  core::Status end_of_stream() const;

 private:
  static std::size_t max_bytes_init(std::size_t n) { return n ? n : kDefaultMaxFrameBytes; }
  core::Error fail(std::string why);
  std::size_t max_bytes_;
  std::shared_ptr<core::Frame> frame_;
  std::uint64_t request_id_ = 0;
  int next_row_ = 0;
};

/// Copies a frame into a protobuf message (prefer encode_frame() on hot paths).
void frame_to_proto(const core::Frame& f, pb::Frame& out);

/// Protocol code for an error (semservo category or system errors).
pb::Code to_code(const std::error_code& ec);
/// A task state as users read it: "queued", "running", "succeeded", "failed", "cancelled"
/// (protobuf's TaskState_Name without its prefix, in lower case); "unknown" for any other value.
std::string task_state_name(pb::TaskState s);
/// Error value from a wire Status (OK gives an empty Status).
core::Error from_proto(const pb::Status& s);

/// An envelope carrying only a Status.
Envelope make_status(pb::Code code, std::string reason, std::uint64_t request_id = 0);
Envelope make_status(const core::Error& e, std::uint64_t request_id = 0);

/// Numeric value of a typed Value (integer, number or flag); invalid_argument for text or unset.
core::Result<double> numeric_value(const pb::Value& v, const std::string& param_name);

/// Human-readable name of an envelope's body ("frame", "set_param", ...; "empty").
std::string body_name(const Envelope& env);

}  // namespace semservo::net

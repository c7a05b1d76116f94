#include "semservo/net/framing.hpp"

#include <algorithm>
#include <cstring>

#include <fmt/format.h>
#include <google/protobuf/io/coded_stream.h>

namespace semservo::net {
using core::Errc;
using core::Error;
using google::protobuf::io::CodedOutputStream;

namespace {
constexpr std::size_t kChunkBytes = 64 * 1024;

}  // namespace

void put_length_prefix(std::uint32_t n, char* out) noexcept {
  for (int i = 0; i < 4; ++i) out[i] = static_cast<char>((n >> (8 * i)) & 0xffu);
}

std::uint32_t get_length_prefix(const char* in) noexcept {
  std::uint32_t n = 0;
  for (int i = 0; i < 4; ++i)
    n |= static_cast<std::uint32_t>(static_cast<unsigned char>(in[i])) << (8 * i);
  return n;
}

std::string WireMessage::flatten() const {
  std::string s = head;
  if (tail_size) s.append(tail, tail_size);
  return s;
}

core::Result<WirePtr> encode(const Envelope& env, std::size_t max_bytes) {
  const std::size_t n = env.ByteSizeLong();
  if (n > max_bytes || n > UINT32_MAX)
    return Error{Errc::invalid_argument,
                 fmt::format("message of {} bytes exceeds the limit of {} bytes", n, max_bytes)};
  auto m = std::make_shared<WireMessage>();
  m->head.resize(kLengthPrefixBytes + n);
  put_length_prefix(static_cast<std::uint32_t>(n), m->head.data());
  if (!env.SerializeToArray(m->head.data() + kLengthPrefixBytes, static_cast<int>(n)))
    return Error{Errc::internal, "cannot serialize message"};
  return WirePtr(std::move(m));
}

core::Result<Envelope> parse_envelope(const char* data, std::size_t n) {
  Envelope env;
  if (n > static_cast<std::size_t>(INT32_MAX) || !env.ParseFromArray(data, static_cast<int>(n)))
    return Error{Errc::protocol_error, fmt::format("unparsable message of {} bytes", n)};
  return env;
}

void FrameDecoder::feed(const char* data, std::size_t n) {
  while (n > 0) {
    std::size_t room = 0;
    char* p = prepare(room);
    const std::size_t k = std::min(room, n);
    std::memcpy(p, data, k);
    commit(k);
    data += k;
    n -= k;
    // Parse lazily: a huge coalesced feed is bounded by the messages' own limits, and the
    // length check in next() runs before the body space is reserved by prepare().
    if (!have_length_ && end_ - pos_ >= kLengthPrefixBytes) {
      const std::uint32_t len = get_length_prefix(buf_.get() + pos_);
      if (len > max_bytes_) {
        // Record the failure now and drop the rest: never buffer an oversized body.
        failed_ = Error{
            Errc::protocol_error,
            fmt::format("message of {} bytes exceeds the limit of {} bytes", len, max_bytes_)};
        return;
      }
    }
  }
}

std::size_t FrameDecoder::wanted() const noexcept {
  const std::size_t have = end_ - pos_;
  if (!have_length_ && have < kLengthPrefixBytes) {
    if (have >= kLengthPrefixBytes) return 0;
    return kLengthPrefixBytes - have;
  }
  const std::size_t len = have_length_ ? length_ : get_length_prefix(buf_.get() + pos_);
  const std::size_t need = kLengthPrefixBytes + len;
  return need > have ? need - have : 0;
}

char* FrameDecoder::prepare(std::size_t& room) {
  // Compact: move unconsumed bytes to the front.
  if (pos_ > 0) {
    const std::size_t have = end_ - pos_;
    if (have) std::memmove(buf_.get(), buf_.get() + pos_, have);
    pos_ = 0;
    end_ = have;
  }
  std::size_t need = kChunkBytes;
  const std::size_t have = end_;
  if (have >= kLengthPrefixBytes) {
    const std::uint32_t len = get_length_prefix(buf_.get());
    // Never reserve space for a body over the limit: next() reports it.
    if (len <= max_bytes_)
      need = std::max(
          need, kLengthPrefixBytes + len - std::min<std::size_t>(have, kLengthPrefixBytes + len));
  }
  if (cap_ - end_ < need) {
    // Room for this message and one more read: a buffer sized to the body alone would be
    // reallocated (and the whole body copied into fresh pages) on the last reads of it.
    const std::size_t cap = end_ + need + kChunkBytes;
    std::unique_ptr<char[]> b(new char[cap]);
    if (end_) std::memcpy(b.get(), buf_.get(), end_);
    buf_ = std::move(b);
    cap_ = cap;
  }
  room = cap_ - end_;
  return buf_.get() + end_;
}

core::Result<bool> FrameDecoder::next_raw(const char** body, std::size_t* n) {
  if (failed_) return failed_;
  const std::size_t have = end_ - pos_;
  if (!have_length_) {
    if (have < kLengthPrefixBytes) return false;
    length_ = get_length_prefix(buf_.get() + pos_);
    if (length_ > max_bytes_) {
      failed_ = Error{
          Errc::protocol_error,
          fmt::format("message of {} bytes exceeds the limit of {} bytes", length_, max_bytes_)};
      return failed_;
    }
    have_length_ = true;
  }
  if (have < kLengthPrefixBytes + length_) return false;
  *body = buf_.get() + pos_ + kLengthPrefixBytes;
  *n = length_;
  // The bytes stay in place until the next prepare()/feed() compacts the buffer.
  pos_ += kLengthPrefixBytes + length_;
  have_length_ = false;
  return true;
}

core::Result<std::optional<Envelope>> FrameDecoder::next() {
  const char* body = nullptr;
  std::size_t n = 0;
  auto r = next_raw(&body, &n);
  if (!r) return r.error();
  if (!*r) return std::optional<Envelope>{};
  auto env = parse_envelope(body, n);
  if (!env) {
    failed_ = env.error();
    return failed_;
  }
  return std::optional<Envelope>(std::move(env).value());
}

core::Status FrameDecoder::end_of_stream() const {
  if (failed_) return failed_;
  if (!mid_message()) return {};
  const std::size_t have = end_ - pos_;
  if (!have_length_ && have < kLengthPrefixBytes)
    return {Errc::protocol_error,
            fmt::format("connection closed inside a length prefix ({} of 4 bytes)", have)};
  const std::size_t len = have_length_ ? length_ : get_length_prefix(buf_.get() + pos_);
  return {Errc::protocol_error,
          fmt::format("connection closed inside a message ({} of {} bytes received)",
                      have - kLengthPrefixBytes, len)};
}

}  // namespace semservo::net

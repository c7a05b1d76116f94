#include "semservo/net/convert.hpp"

#include <algorithm>
#include <cctype>
#include <cstring>
#include <mutex>
#include <string_view>
#include <utility>
#include <vector>

#include <fmt/format.h>
#include <google/protobuf/io/coded_stream.h>
#include <google/protobuf/wire_format_lite.h>

#include "semservo/v1/frame.pb.h"
#include "semservo/v1/task.pb.h"

namespace semservo::net {
using core::Errc;
using core::Error;

namespace {
/// Pixel buffers for received frames, recycled. glibc maps every allocation above 32 MiB (a
/// 4096x4096 16-bit frame is exactly 32 MiB) freshly with mmap and unmaps it on free, so each
/// such frame cost 8192 page faults on the network thread: slow enough on a virtual machine that
/// the control server's one network thread fell behind and starved its client writes. Buffers of
/// at least kMinBytes come from here; freed ones wait for reuse up to kMaxPooledBytes in total.
class FrameBufferPool final : public cv::MatAllocator {
 public:
  static constexpr std::size_t kMinBytes = 1u << 20;
  static constexpr std::size_t kMaxPooledBytes = 256u << 20;

  cv::UMatData* allocate(int dims, const int* sizes, int type, void* data0, std::size_t* step,
                         cv::AccessFlag, cv::UMatUsageFlags) const override {
    std::size_t total = CV_ELEM_SIZE(type);
    for (int i = dims - 1; i >= 0; --i) {
      if (step) {
        if (data0 && step[i] != cv::Mat::AUTO_STEP)
          total = step[i];
        else
          step[i] = total;
      }
      total *= static_cast<std::size_t>(sizes[i]);
    }
    auto* u = new cv::UMatData(this);
    u->size = total;
    if (data0) {
      u->data = u->origdata = static_cast<uchar*>(data0);
      u->flags |= cv::UMatData::USER_ALLOCATED;
      return u;
    }
    uchar* p = take(total);
    if (!p) p = static_cast<uchar*>(cv::fastMalloc(total));
    u->data = u->origdata = p;
    return u;
  }
  bool allocate(cv::UMatData* u, cv::AccessFlag, cv::UMatUsageFlags) const override {
    return u != nullptr;
  }
  void deallocate(cv::UMatData* u) const override {
    if (!u) return;
    if (!(u->flags & cv::UMatData::USER_ALLOCATED) && !give(u->origdata, u->size))
      cv::fastFree(u->origdata);
    delete u;
  }

 private:
  uchar* take(std::size_t n) const {
    std::lock_guard lk(m_);
    for (auto it = free_.begin(); it != free_.end(); ++it) {
      if (it->first != n) continue;
      uchar* p = it->second;
      free_.erase(it);
      pooled_ -= n;
      return p;
    }
    return nullptr;
  }
  bool give(uchar* p, std::size_t n) const {
    std::lock_guard lk(m_);
    if (pooled_ + n > kMaxPooledBytes) {
      // Make room by freeing buffers of other sizes (the frame size changed).
      for (auto it = free_.begin(); it != free_.end() && pooled_ + n > kMaxPooledBytes;) {
        if (it->first == n) {
          ++it;
          continue;
        }
        cv::fastFree(it->second);
        pooled_ -= it->first;
        it = free_.erase(it);
      }
      if (pooled_ + n > kMaxPooledBytes) return false;
    }
    free_.emplace_back(n, p);
    pooled_ += n;
    return true;
  }
  mutable std::mutex m_;
  mutable std::vector<std::pair<std::size_t, uchar*>> free_;
  mutable std::size_t pooled_ = 0;
};

/// Allocates a received frame's pixels (large ones from the pool). The pool is never destroyed:
/// frames may be released by any thread until the process is gone.
void create_frame_image(cv::Mat& m, int rows, int cols, int type) {
  static FrameBufferPool* const pool = new FrameBufferPool;
  if (static_cast<std::size_t>(rows) * static_cast<std::size_t>(cols) * CV_ELEM_SIZE(type) >=
      FrameBufferPool::kMinBytes)
    m.allocator = pool;
  m.create(rows, cols, type);
}
}  // namespace

void to_proto(const core::FrameHeader& h, pb::FrameHeader& o) {
  o.set_sequence(h.sequence);
  o.set_scan_start_ns(h.scan_start_ns);
  o.set_scan_end_ns(h.scan_end_ns);
  o.set_width(static_cast<std::uint32_t>(h.width));
  o.set_height(static_cast<std::uint32_t>(h.height));
  o.set_bit_depth(static_cast<std::uint32_t>(h.bit_depth));
  o.set_pixel_size_nm(h.pixel_size_nm);
  o.set_dwell_ns(h.dwell_ns);
  o.set_magnification(h.magnification);
  o.set_wd_mm(h.wd_mm);
  o.set_focus_step(h.focus_step);
  o.set_scan_rotation_deg(h.scan_rotation_deg);
  auto* s = o.mutable_stage();
  s->set_x_um(h.stage.x_um);
  s->set_y_um(h.stage.y_um);
  s->set_z_um(h.stage.z_um);
  o.set_settings_generation(h.settings_generation);
  o.set_line_repeat(static_cast<std::uint32_t>(h.line_repeat));
  o.set_frame_repeat(static_cast<std::uint32_t>(h.frame_repeat));
  o.set_beam_kv(h.beam_kv);
  o.set_probe_current_pa(h.probe_current_pa);
  o.set_brightness(h.brightness);
  o.set_contrast(h.contrast);
  o.set_stigmator_x(h.stigmator_x);
  o.set_stigmator_y(h.stigmator_y);
  o.set_aperture_um(h.aperture_um);
  o.set_raster_width(static_cast<std::uint32_t>(h.raster_width));
  o.set_raster_height(static_cast<std::uint32_t>(h.raster_height));
  o.set_scan_x(static_cast<std::uint32_t>(h.scan_x));
  o.set_scan_y(static_cast<std::uint32_t>(h.scan_y));
  o.set_scan_w(static_cast<std::uint32_t>(h.scan_w));
  o.set_scan_h(static_cast<std::uint32_t>(h.scan_h));
  o.set_scan_step(static_cast<std::uint32_t>(h.scan_step));
  o.set_beam_shift_x_um(h.beam_shift_x_um);
  o.set_beam_shift_y_um(h.beam_shift_y_um);
}

core::FrameHeader from_proto(const pb::FrameHeader& o) {
  core::FrameHeader h;
  h.sequence = o.sequence();
  h.scan_start_ns = o.scan_start_ns();
  h.scan_end_ns = o.scan_end_ns();
  h.width = static_cast<int>(o.width());
  h.height = static_cast<int>(o.height());
  h.bit_depth = static_cast<int>(o.bit_depth());
  h.pixel_size_nm = o.pixel_size_nm();
  h.dwell_ns = o.dwell_ns();
  h.magnification = o.magnification();
  h.wd_mm = o.wd_mm();
  h.focus_step = o.focus_step();
  h.scan_rotation_deg = o.scan_rotation_deg();
  h.stage = {o.stage().x_um(), o.stage().y_um(), o.stage().z_um()};
  h.settings_generation = o.settings_generation();
  h.line_repeat = static_cast<int>(o.line_repeat());
  h.frame_repeat = static_cast<int>(o.frame_repeat());
  h.beam_kv = o.beam_kv();
  h.probe_current_pa = o.probe_current_pa();
  h.brightness = o.brightness();
  h.contrast = o.contrast();
  h.stigmator_x = o.stigmator_x();
  h.stigmator_y = o.stigmator_y();
  h.aperture_um = o.aperture_um();
  h.raster_width = static_cast<int>(o.raster_width());
  h.raster_height = static_cast<int>(o.raster_height());
  h.scan_x = static_cast<int>(o.scan_x());
  h.scan_y = static_cast<int>(o.scan_y());
  h.scan_w = static_cast<int>(o.scan_w());
  h.scan_h = static_cast<int>(o.scan_h());
  h.scan_step = static_cast<int>(o.scan_step());
  h.beam_shift_x_um = o.beam_shift_x_um();
  h.beam_shift_y_um = o.beam_shift_y_um();
  return h;
}

core::Result<core::FramePtr> frame_from_proto(const pb::Frame& f) {
  const auto& h = f.header();
  if (h.bit_depth() != 8 && h.bit_depth() != 16)
    return Error{Errc::protocol_error,
                 fmt::format("frame {}: bit depth {} is not 8 or 16", h.sequence(), h.bit_depth())};
  if (h.width() == 0 || h.height() == 0 || h.width() > 65536 || h.height() > 65536)
    return Error{Errc::protocol_error, fmt::format("frame {}: size {}x{} is not a valid image size",
                                                   h.sequence(), h.width(), h.height())};
  const std::size_t bpp = h.bit_depth() / 8;
  const std::size_t expect = std::size_t{h.width()} * h.height() * bpp;
  if (f.payload().size() != expect)
    return Error{
        Errc::protocol_error,
        fmt::format("frame {}: payload has {} bytes, {}x{} at {} bit needs {}", h.sequence(),
                    f.payload().size(), h.width(), h.height(), h.bit_depth(), expect)};
  auto out = std::make_shared<core::Frame>();
  out->header = from_proto(h);
  create_frame_image(out->image, static_cast<int>(h.height()), static_cast<int>(h.width()),
                     bpp == 1 ? CV_8UC1 : CV_16UC1);
  // Wire order is little-endian, which is the host order on every platform we build for.
  std::memcpy(out->image.data, f.payload().data(), expect);
  return core::FramePtr(std::move(out));
}

core::Result<std::optional<core::FramePtr>> decode_pushed_frame(const char* body, std::size_t n) {
  using google::protobuf::internal::WireFormatLite;
  using google::protobuf::io::CodedInputStream;
  const auto none = std::optional<core::FramePtr>{};
  if (n > static_cast<std::size_t>(INT32_MAX)) return none;
  const auto* data = reinterpret_cast<const std::uint8_t*>(body);
  // Envelope: only field 22 (frame) may be present.
  CodedInputStream in(data, static_cast<int>(n));
  std::uint32_t tag = in.ReadTag();
  if (tag != ((22u << 3) | WireFormatLite::WIRETYPE_LENGTH_DELIMITED)) return none;
  std::uint32_t frame_len = 0;
  if (!in.ReadVarint32(&frame_len)) return none;
  const int frame_at = in.CurrentPosition();
  if (static_cast<std::size_t>(frame_at) + frame_len != n)
    return none;  // trailing fields: slow path
  // Frame: field 1 header, field 2 payload, in any order, each at most once.
  CodedInputStream fin(data + frame_at, static_cast<int>(frame_len));
  pb::FrameHeader header;
  bool have_header = false;
  const char* payload = nullptr;
  std::size_t payload_len = 0;
  while ((tag = fin.ReadTag()) != 0) {
    std::uint32_t len = 0;
    if ((tag & 7u) != WireFormatLite::WIRETYPE_LENGTH_DELIMITED || !fin.ReadVarint32(&len))
      return none;
    const int at = fin.CurrentPosition();
    if (static_cast<std::size_t>(at) + len > frame_len) return none;
    const char* p = body + frame_at + at;
    if ((tag >> 3) == 1) {
      if (!header.ParseFromArray(p, static_cast<int>(len))) return none;
      have_header = true;
    } else if ((tag >> 3) == 2) {
      payload = p;
      payload_len = len;
    } else {
      return none;
    }
    if (!fin.Skip(static_cast<int>(len))) return none;
  }
  if (!have_header) return none;
  const auto& h = header;
  if (h.bit_depth() != 8 && h.bit_depth() != 16)
    return Error{Errc::protocol_error,
                 fmt::format("frame {}: bit depth {} is not 8 or 16", h.sequence(), h.bit_depth())};
  if (h.width() == 0 || h.height() == 0 || h.width() > 65536 || h.height() > 65536)
    return Error{Errc::protocol_error, fmt::format("frame {}: size {}x{} is not a valid image size",
                                                   h.sequence(), h.width(), h.height())};
  const std::size_t bpp = h.bit_depth() / 8;
  const std::size_t expect = std::size_t{h.width()} * h.height() * bpp;
  if (payload_len != expect)
    return Error{
        Errc::protocol_error,
        fmt::format("frame {}: payload has {} bytes, {}x{} at {} bit needs {}", h.sequence(),
                    payload_len, h.width(), h.height(), h.bit_depth(), expect)};
  auto out = std::make_shared<core::Frame>();
  out->header = from_proto(h);
  create_frame_image(out->image, static_cast<int>(h.height()), static_cast<int>(h.width()),
                     bpp == 1 ? CV_8UC1 : CV_16UC1);
  std::memcpy(out->image.data, payload, expect);
  return std::optional<core::FramePtr>(core::FramePtr(std::move(out)));
}

namespace {
/// Top-level fields of a frame_start / frame_lines envelope, located without copying.
struct PartFields {
  std::uint64_t request_id = 0;
  int field = 0;  ///< 24 frame_start, 25 frame_lines, 0 neither
  const char* body = nullptr;
  std::size_t len = 0;
};

/// Walks an envelope's top-level fields; false when it is not well-formed protobuf.
bool scan_part(const char* data, std::size_t n, PartFields& out) {
  using google::protobuf::internal::WireFormatLite;
  using google::protobuf::io::CodedInputStream;
  if (n > static_cast<std::size_t>(INT32_MAX)) return false;
  CodedInputStream in(reinterpret_cast<const std::uint8_t*>(data), static_cast<int>(n));
  in.SetTotalBytesLimit(INT32_MAX);
  std::uint32_t tag = 0;
  while ((tag = in.ReadTag()) != 0) {
    const int field = static_cast<int>(tag >> 3);
    if (field == 1 && (tag & 7u) == WireFormatLite::WIRETYPE_VARINT) {
      if (!in.ReadVarint64(&out.request_id)) return false;
    } else if ((field == 24 || field == 25) &&
               (tag & 7u) == WireFormatLite::WIRETYPE_LENGTH_DELIMITED) {
      std::uint32_t len = 0;
      if (!in.ReadVarint32(&len)) return false;
      const int at = in.CurrentPosition();
      if (static_cast<std::size_t>(at) + len > n) return false;
      out.field = field;
      out.body = data + at;
      out.len = len;
      if (!in.Skip(static_cast<int>(len))) return false;
    } else {
      // Another body field makes this a different message (oneof: the last one wins).
      if (field >= 10) out.field = 0;
      if (!WireFormatLite::SkipField(&in, tag)) return false;
    }
  }
  return in.ConsumedEntireMessage() || in.CurrentPosition() == static_cast<int>(n);
}
}  // namespace

bool FrameAssembler::is_part(const char* body, std::size_t n) {
  PartFields p;
  return scan_part(body, n, p) && p.field != 0;
}

core::Error FrameAssembler::fail(std::string why) {
  frame_.reset();
  next_row_ = 0;
  return Error{Errc::protocol_error, std::move(why)};
}

core::Result<std::optional<FrameAssembler::Complete>> FrameAssembler::feed(const char* data,
                                                                           std::size_t n) {
  using google::protobuf::internal::WireFormatLite;
  using google::protobuf::io::CodedInputStream;
  const auto more = std::optional<Complete>{};
  PartFields p;
  if (!scan_part(data, n, p) || p.field == 0)
    return fail(fmt::format("unparsable frame block message of {} bytes", n));
  if (p.field == 24) {
    pb::FrameStart st;
    if (!st.ParseFromArray(p.body, static_cast<int>(p.len))) return fail("unparsable frame_start");
    const auto& h = st.header();
    if (frame_)
      return fail(fmt::format(
          "frame_start for frame {} while frame {} is incomplete (row {} of {} received)",
          h.sequence(), frame_->header.sequence, next_row_, frame_->header.height));
    if (h.bit_depth() != 8 && h.bit_depth() != 16)
      return fail(
          fmt::format("frame {}: bit depth {} is not 8 or 16", h.sequence(), h.bit_depth()));
    if (h.width() == 0 || h.height() == 0 || h.width() > 65536 || h.height() > 65536)
      return fail(fmt::format("frame {}: size {}x{} is not a valid image size", h.sequence(),
                              h.width(), h.height()));
    const std::size_t bytes = std::size_t{h.width()} * h.height() * (h.bit_depth() / 8);
    if (bytes > max_bytes_)
      return fail(fmt::format(
          "frame {}: {}x{} at {} bit is {} bytes, over the reassembly limit of {} bytes",
          h.sequence(), h.width(), h.height(), h.bit_depth(), bytes, max_bytes_));
    auto f = std::make_shared<core::Frame>();
    f->header = from_proto(h);
    create_frame_image(f->image, static_cast<int>(h.height()), static_cast<int>(h.width()),
                       h.bit_depth() == 8 ? CV_8UC1 : CV_16UC1);
    frame_ = std::move(f);
    request_id_ = p.request_id;
    next_row_ = 0;
    return more;
  }
  // frame_lines: sequence 1, first_row 2, rows 3 (varints), payload 4.
  std::uint64_t seq = 0, first = 0, rows = 0;
  const char* payload = nullptr;
  std::size_t payload_len = 0;
  CodedInputStream in(reinterpret_cast<const std::uint8_t*>(p.body), static_cast<int>(p.len));
  std::uint32_t tag = 0;
  while ((tag = in.ReadTag()) != 0) {
    const int field = static_cast<int>(tag >> 3);
    const bool varint = (tag & 7u) == WireFormatLite::WIRETYPE_VARINT;
    if (varint && field >= 1 && field <= 3) {
      std::uint64_t v = 0;
      if (!in.ReadVarint64(&v)) return fail("unparsable frame_lines");
      (field == 1 ? seq : field == 2 ? first : rows) = v;
    } else if (field == 4 && (tag & 7u) == WireFormatLite::WIRETYPE_LENGTH_DELIMITED) {
      std::uint32_t len = 0;
      if (!in.ReadVarint32(&len)) return fail("unparsable frame_lines");
      const int at = in.CurrentPosition();
      if (static_cast<std::size_t>(at) + len > p.len) return fail("unparsable frame_lines");
      payload = p.body + at;
      payload_len = len;
      if (!in.Skip(static_cast<int>(len))) return fail("unparsable frame_lines");
    } else if (!WireFormatLite::SkipField(&in, tag)) {
      return fail("unparsable frame_lines");
    }
  }
  if (!frame_)
    return fail(fmt::format("frame_lines for frame {} (rows {}..{}) without its frame_start", seq,
                            first, first + rows));
  const auto& h = frame_->header;
  if (seq != h.sequence)
    return fail(fmt::format("frame_lines for frame {} inside frame {} (row {} of {} received)", seq,
                            h.sequence, next_row_, h.height));
  if (p.request_id != request_id_)
    return fail(
        fmt::format("frame {}: a block with request_id {} in a frame sent for request_id {}",
                    h.sequence, p.request_id, request_id_));
  if (first != static_cast<std::uint64_t>(next_row_))
    return fail(fmt::format(
        "frame {}: block at row {} where row {} was due (blocks missing or out of order)",
        h.sequence, first, next_row_));
  if (rows == 0 || first + rows > static_cast<std::uint64_t>(h.height))
    return fail(fmt::format("frame {}: block of rows {}..{} outside the frame's {} rows",
                            h.sequence, first, first + rows, h.height));
  const std::size_t row_bytes = frame_->image.cols * frame_->image.elemSize();
  if (payload_len != rows * row_bytes)
    return fail(
        fmt::format("frame {}: block of {} rows has {} bytes, {} rows of {} px at {} bit need {}",
                    h.sequence, rows, payload_len, rows, h.width, h.bit_depth, rows * row_bytes));
  std::memcpy(frame_->image.ptr(static_cast<int>(first)), payload, payload_len);
  next_row_ = static_cast<int>(first + rows);
  if (next_row_ < h.height) return more;
  Complete done{request_id_, core::FramePtr(std::move(frame_))};
  frame_.reset();
  next_row_ = 0;
  return std::optional<Complete>(std::move(done));
}

core::Status FrameAssembler::end_of_stream() const {
  if (!frame_) return {};
  return {Errc::protocol_error,
          fmt::format("connection closed inside frame {} (row {} of {} received)",
                      frame_->header.sequence, next_row_, frame_->header.height)};
}

void frame_to_proto(const core::Frame& f, pb::Frame& out) {
  to_proto(f.header, *out.mutable_header());
  cv::Mat m = f.image.isContinuous() ? f.image : f.image.clone();
  out.set_payload(reinterpret_cast<const char*>(m.data), m.total() * m.elemSize());
}

namespace {
/// FrameStart, then FrameLines blocks referencing the rows in place (frame.proto).
core::Result<WirePtr> encode_frame_blocks(const core::FramePtr& keep, const pb::FrameHeader& hdr,
                                          std::uint64_t request_id, std::size_t max_bytes) {
  using google::protobuf::io::CodedOutputStream;
  const cv::Mat& img = keep->image;
  const std::size_t row_bytes = img.cols * img.elemSize();
  constexpr std::size_t kBlockOverhead = 64;  // envelope and FrameLines fields around the pixels
  const std::size_t budget =
      std::min(kFrameBlockBytes, max_bytes > kBlockOverhead ? max_bytes - kBlockOverhead : 0);
  if (row_bytes == 0 || row_bytes > budget)
    return Error{
        Errc::invalid_argument,
        fmt::format(
            "frame {}: one row of {}x{} at {} bit ({} bytes) does not fit a message of {} bytes",
            keep->header.sequence, img.cols, img.rows, keep->header.bit_depth, row_bytes,
            max_bytes)};
  const int rows_per_block = static_cast<int>(budget / row_bytes);
  Envelope start;
  start.set_request_id(request_id);
  *start.mutable_frame_start()->mutable_header() = hdr;
  start.mutable_frame_start()->set_rows_per_block(static_cast<std::uint32_t>(rows_per_block));
  auto first = encode(start, max_bytes);
  if (!first) return first.error();
  auto m = std::make_shared<WireMessage>(**first);
  for (int y = 0; y < img.rows; y += rows_per_block) {
    const int rows = std::min(rows_per_block, img.rows - y);
    const std::size_t payload = static_cast<std::size_t>(rows) * row_bytes;
    const std::size_t lines_len =
        1 + CodedOutputStream::VarintSize64(keep->header.sequence) + 1 +
        CodedOutputStream::VarintSize32(static_cast<std::uint32_t>(y)) + 1 +
        CodedOutputStream::VarintSize32(static_cast<std::uint32_t>(rows)) + 1 +
        CodedOutputStream::VarintSize64(payload) + payload;
    const std::size_t env_len = (request_id ? 1 + CodedOutputStream::VarintSize64(request_id) : 0) +
                                2 + CodedOutputStream::VarintSize64(lines_len) + lines_len;
    auto b = std::make_shared<WireMessage>();
    b->head.resize(kLengthPrefixBytes + env_len - payload);
    auto* p = reinterpret_cast<std::uint8_t*>(b->head.data());
    put_length_prefix(static_cast<std::uint32_t>(env_len), reinterpret_cast<char*>(p));
    p += kLengthPrefixBytes;
    if (request_id) {
      *p++ = 0x08;
      p = CodedOutputStream::WriteVarint64ToArray(request_id, p);
    }
    *p++ = static_cast<std::uint8_t>((25 << 3 | 2) & 0x7f) | 0x80;
    *p++ = static_cast<std::uint8_t>((25 << 3 | 2) >> 7);
    p = CodedOutputStream::WriteVarint64ToArray(lines_len, p);
    *p++ = 0x08;
    p = CodedOutputStream::WriteVarint64ToArray(keep->header.sequence, p);
    *p++ = 0x10;
    p = CodedOutputStream::WriteVarint32ToArray(static_cast<std::uint32_t>(y), p);
    *p++ = 0x18;
    p = CodedOutputStream::WriteVarint32ToArray(static_cast<std::uint32_t>(rows), p);
    *p++ = 0x22;
    p = CodedOutputStream::WriteVarint64ToArray(payload, p);
    if (reinterpret_cast<char*>(p) != b->head.data() + b->head.size())
      return Error{Errc::internal, "frame block encoding size mismatch"};
    b->tail = reinterpret_cast<const char*>(img.ptr(y));
    b->tail_size = payload;
    b->owner = keep;
    m->then.push_back(std::move(b));
  }
  return WirePtr(std::move(m));
}
}  // namespace

core::Result<WirePtr> encode_frame(const core::FramePtr& frame, std::uint64_t request_id,
                                   std::size_t max_bytes) {
  using google::protobuf::io::CodedOutputStream;
  if (!frame) return Error{Errc::invalid_argument, "no frame to encode"};
  core::FramePtr keep = frame;
  if (!frame->image.isContinuous()) {
    auto copy = std::make_shared<core::Frame>(*frame);
    copy->image = frame->image.clone();
    keep = std::move(copy);
  }
  const cv::Mat& img = keep->image;
  const std::size_t payload = img.total() * img.elemSize();
  pb::FrameHeader hdr;
  to_proto(keep->header, hdr);
  const std::size_t hdr_len = hdr.ByteSizeLong();

  // Field tags: Envelope.request_id = 1 (varint), Envelope.frame = 22, Frame.header = 1,
  // Frame.payload = 2 (length-delimited). Protobuf writes fields in number order.
  const std::size_t frame_len =
      1 + CodedOutputStream::VarintSize64(hdr_len) + hdr_len +
      (payload ? 1 + CodedOutputStream::VarintSize64(payload) + payload : 0);
  const std::size_t env_len = (request_id ? 1 + CodedOutputStream::VarintSize64(request_id) : 0) +
                              2 + CodedOutputStream::VarintSize64(frame_len) + frame_len;
  if (env_len > max_bytes || env_len > UINT32_MAX)
    return encode_frame_blocks(keep, hdr, request_id, max_bytes);

  auto m = std::make_shared<WireMessage>();
  const std::size_t head_len = kLengthPrefixBytes + env_len - payload;
  m->head.resize(head_len);
  auto* p = reinterpret_cast<std::uint8_t*>(m->head.data());
  put_length_prefix(static_cast<std::uint32_t>(env_len), reinterpret_cast<char*>(p));
  p += kLengthPrefixBytes;
  if (request_id) {
    *p++ = 0x08;
    p = CodedOutputStream::WriteVarint64ToArray(request_id, p);
  }
  *p++ = static_cast<std::uint8_t>((22 << 3 | 2) & 0x7f) | 0x80;
  *p++ = static_cast<std::uint8_t>((22 << 3 | 2) >> 7);
  p = CodedOutputStream::WriteVarint64ToArray(frame_len, p);
  *p++ = 0x0a;
  p = CodedOutputStream::WriteVarint64ToArray(hdr_len, p);
  hdr.SerializeWithCachedSizesToArray(p);
  p += hdr_len;
  if (payload) {
    *p++ = 0x12;
    p = CodedOutputStream::WriteVarint64ToArray(payload, p);
  }
  if (reinterpret_cast<char*>(p) != m->head.data() + head_len)
    return Error{Errc::internal, "frame encoding size mismatch"};
  m->tail = reinterpret_cast<const char*>(img.data);
  m->tail_size = payload;
  m->owner = keep;
  return WirePtr(std::move(m));
}

pb::Code to_code(const std::error_code& ec) {
  if (!ec) return pb::OK;
  if (ec.category() == core::semservo_category()) {
    switch (static_cast<Errc>(ec.value())) {
      case Errc::ok:
        return pb::OK;
      case Errc::invalid_argument:
        return pb::INVALID_ARGUMENT;
      case Errc::out_of_range:
        return pb::OUT_OF_RANGE;
      case Errc::not_found:
        return pb::NOT_FOUND;
      case Errc::unauthenticated:
        return pb::UNAUTHENTICATED;
      case Errc::permission_denied:
        return pb::PERMISSION_DENIED;
      case Errc::unavailable:
        return pb::UNAVAILABLE;
      case Errc::busy:
        return pb::BUSY;
      case Errc::failed_precondition:
        return pb::FAILED_PRECONDITION;
      case Errc::timeout:
        return pb::DEADLINE_EXCEEDED;
      case Errc::protocol_error:
        return pb::PROTOCOL_ERROR;
      case Errc::internal:
        return pb::INTERNAL;
      case Errc::cancelled:
        return pb::CANCELLED;
      case Errc::unimplemented:
        return pb::UNIMPLEMENTED;
    }
  }
  if (ec == std::errc::timed_out) return pb::DEADLINE_EXCEEDED;
  return pb::UNAVAILABLE;
}

std::string task_state_name(pb::TaskState s) {
  constexpr std::string_view prefix = "TASK_STATE_";
  if (s == pb::TASK_STATE_UNSPECIFIED || !pb::TaskState_IsValid(s)) return "unknown";
  std::string name = pb::TaskState_Name(s).substr(prefix.size());
  std::transform(name.begin(), name.end(), name.begin(),
                 [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  return name;
}

core::Error from_proto(const pb::Status& s) {
  Errc e = Errc::internal;
  switch (s.code()) {
    case pb::OK:
      return {};
    case pb::INVALID_ARGUMENT:
      e = Errc::invalid_argument;
      break;
    case pb::OUT_OF_RANGE:
      e = Errc::out_of_range;
      break;
    case pb::NOT_FOUND:
      e = Errc::not_found;
      break;
    case pb::UNAUTHENTICATED:
      e = Errc::unauthenticated;
      break;
    case pb::PERMISSION_DENIED:
      e = Errc::permission_denied;
      break;
    case pb::UNAVAILABLE:
      e = Errc::unavailable;
      break;
    case pb::BUSY:
      e = Errc::busy;
      break;
    case pb::FAILED_PRECONDITION:
      e = Errc::failed_precondition;
      break;
    case pb::DEADLINE_EXCEEDED:
      e = Errc::timeout;
      break;
    case pb::PROTOCOL_ERROR:
      e = Errc::protocol_error;
      break;
    case pb::CANCELLED:
      e = Errc::cancelled;
      break;
    case pb::UNIMPLEMENTED:
      e = Errc::unimplemented;
      break;
    default:
      e = Errc::internal;
      break;
  }
  return {e, s.reason().empty() ? core::make_error_code(e).message() : s.reason()};
}

Envelope make_status(pb::Code code, std::string reason, std::uint64_t request_id) {
  Envelope env;
  env.set_request_id(request_id);
  env.mutable_status()->set_code(code);
  env.mutable_status()->set_reason(std::move(reason));
  return env;
}

Envelope make_status(const core::Error& e, std::uint64_t request_id) {
  return make_status(to_code(e.code), e.message(), request_id);
}

core::Result<double> numeric_value(const pb::Value& v, const std::string& name) {
  switch (v.kind_case()) {
    case pb::Value::kNumber:
      return v.number();
    case pb::Value::kInteger:
      return static_cast<double>(v.integer());
    case pb::Value::kFlag:
      return v.flag() ? 1.0 : 0.0;
    case pb::Value::kText:
      return Error{Errc::invalid_argument,
                   fmt::format("{}: value '{}' is not a number", name, v.text())};
    default:
      return Error{Errc::invalid_argument, fmt::format("{}: no value given", name)};
  }
}

std::string body_name(const Envelope& env) {
  if (env.body_case() == Envelope::BODY_NOT_SET) return "empty";
  const auto* f = Envelope::descriptor()->FindFieldByNumber(static_cast<int>(env.body_case()));
  return f ? f->name() : "unknown";
}

}  // namespace semservo::net

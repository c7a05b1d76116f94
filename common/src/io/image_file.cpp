#include "semservo/io/image_file.hpp"

#include <cerrno>
#include <cstdarg>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>

#include <fmt/format.h>
#include <tiffio.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace semservo::io {
using core::Errc;
using core::Error;
using nlohmann::json;

namespace {
struct TiffCloser {
  void operator()(TIFF* t) const { TIFFClose(t); }
};
using TiffPtr = std::unique_ptr<TIFF, TiffCloser>;

/// Collects what libtiff says about one file instead of printing it, so a failed write can say why.
struct TiffDiagnostics {
  std::string error;
  static int on_error(TIFF*, void* user, const char* module, const char* fmt_, va_list ap) {
    auto* self = static_cast<TiffDiagnostics*>(user);
    char buf[512];
    std::vsnprintf(buf, sizeof buf, fmt_, ap);
    if (self->error.empty())
      self->error = module != nullptr && *module ? fmt::format("{}: {}", module, buf) : buf;
    return 1;  // handled: libtiff's global handler stays silent
  }
  static int on_warning(TIFF*, void*, const char*, const char*, va_list) { return 1; }
};

/// Opens `path` for writing with libtiff's messages going to `diag`.
TiffPtr open_for_writing(const std::string& path, TiffDiagnostics& diag) {
  TIFFOpenOptions* opts = TIFFOpenOptionsAlloc();
  TIFFOpenOptionsSetErrorHandlerExtR(opts, &TiffDiagnostics::on_error, &diag);
  TIFFOpenOptionsSetWarningHandlerExtR(opts, &TiffDiagnostics::on_warning, &diag);
  TiffPtr t(TIFFOpenExt(path.c_str(), "w", opts));
  TIFFOpenOptionsFree(opts);
  return t;
}

/// "cannot write <path>: <system error> (<libtiff's message>)"; errno is what the failed write
/// left (ENOSPC on a full disk, EFBIG over a file size limit, EACCES, EROFS, ...).
std::string write_failure(const std::string& path, const char* what, int err,
                          const TiffDiagnostics& diag) {
  std::string why = err != 0 ? std::string(std::strerror(err)) : std::string("write failed");
  if (!diag.error.empty()) why += " (" + diag.error + ")";
  return fmt::format("cannot {} {}: {}", what, path, why);
}

void quiet_libtiff() {
  static const bool once = [] {
    TIFFSetWarningHandler(nullptr);
    TIFFSetErrorHandler(nullptr);
    return true;
  }();
  (void)once;
}

std::string description_for(const cv::Mat& img, double pixel_size_nm, const json& meta) {
  // ImageJ reads "key=value" lines when the description starts with "ImageJ="; unknown keys
  // (our semservo= line) are ignored by it.
  std::ostringstream d;
  d << "ImageJ=1.11a\n";
  if (pixel_size_nm > 0) d << "unit=micron\n";
  if (img.depth() == CV_16U) d << "min=0\nmax=65535\n";
  if (img.depth() == CV_8U) d << "min=0\nmax=255\n";
  d << "semservo=" << meta.dump() << "\n";
  return d.str();
}
}  // namespace

json header_to_json(const core::FrameHeader& h) {
  return json{{"sequence", h.sequence},
              {"scan_start_ns", h.scan_start_ns},
              {"scan_end_ns", h.scan_end_ns},
              {"width", h.width},
              {"height", h.height},
              {"bit_depth", h.bit_depth},
              {"pixel_size_nm", h.pixel_size_nm},
              {"dwell_ns", h.dwell_ns},
              {"magnification", h.magnification},
              {"wd_mm", h.wd_mm},
              {"focus_step", h.focus_step},
              {"scan_rotation_deg", h.scan_rotation_deg},
              {"stage_um", {{"x", h.stage.x_um}, {"y", h.stage.y_um}, {"z", h.stage.z_um}}},
              {"settings_generation", h.settings_generation},
              {"line_repeat", h.line_repeat},
              {"frame_repeat", h.frame_repeat},
              {"beam_kv", h.beam_kv},
              {"probe_current_pa", h.probe_current_pa},
              {"brightness", h.brightness},
              {"contrast", h.contrast},
              {"stigmator_x", h.stigmator_x},
              {"stigmator_y", h.stigmator_y},
              {"aperture_um", h.aperture_um},
              {"raster_width", h.raster_width},
              {"raster_height", h.raster_height},
              {"scan_x", h.scan_x},
              {"scan_y", h.scan_y},
              {"scan_w", h.scan_w},
              {"scan_h", h.scan_h},
              {"scan_step", h.scan_step},
              {"beam_shift_x_um", h.beam_shift_x_um},
              {"beam_shift_y_um", h.beam_shift_y_um}};
}

core::FrameHeader header_from_json(const json& j) {
  core::FrameHeader h;
  auto get = [&](const char* k, auto& v) {
    if (j.contains(k) && !j[k].is_null()) v = j[k].get<std::decay_t<decltype(v)>>();
  };
  get("sequence", h.sequence);
  get("scan_start_ns", h.scan_start_ns);
  get("scan_end_ns", h.scan_end_ns);
  get("width", h.width);
  get("height", h.height);
  get("bit_depth", h.bit_depth);
  get("pixel_size_nm", h.pixel_size_nm);
  get("dwell_ns", h.dwell_ns);
  get("magnification", h.magnification);
  get("wd_mm", h.wd_mm);
  get("focus_step", h.focus_step);
  get("scan_rotation_deg", h.scan_rotation_deg);
  if (j.contains("stage_um")) {
    const auto& s = j["stage_um"];
    h.stage = {s.value("x", 0.0), s.value("y", 0.0), s.value("z", 0.0)};
  }
  get("settings_generation", h.settings_generation);
  get("line_repeat", h.line_repeat);
  get("frame_repeat", h.frame_repeat);
  get("beam_kv", h.beam_kv);
  get("probe_current_pa", h.probe_current_pa);
  get("brightness", h.brightness);
  get("contrast", h.contrast);
  get("stigmator_x", h.stigmator_x);
  get("stigmator_y", h.stigmator_y);
  get("aperture_um", h.aperture_um);
  get("raster_width", h.raster_width);
  get("raster_height", h.raster_height);
  get("scan_x", h.scan_x);
  get("scan_y", h.scan_y);
  get("scan_w", h.scan_w);
  get("scan_h", h.scan_h);
  get("scan_step", h.scan_step);
  get("beam_shift_x_um", h.beam_shift_x_um);
  get("beam_shift_y_um", h.beam_shift_y_um);
  return h;
}

core::Status write_tiff(const std::string& path, const cv::Mat& image, double pixel_size_nm,
                        const json& metadata) {
  quiet_libtiff();
  if (image.empty()) return {Errc::invalid_argument, fmt::format("{}: no image to write", path)};
  if (image.channels() != 1)
    return {
        Errc::invalid_argument,
        fmt::format("{}: only single-channel images are written (got {})", path, image.channels())};
  int bits = 0;
  int format = SAMPLEFORMAT_UINT;
  switch (image.depth()) {
    case CV_8U:
      bits = 8;
      break;
    case CV_16U:
      bits = 16;
      break;
    case CV_32F:
      bits = 32;
      format = SAMPLEFORMAT_IEEEFP;
      break;
    default:
      return {Errc::invalid_argument,
              fmt::format("{}: pixel type {} is not 8-bit, 16-bit or float", path, image.type())};
  }
  TiffDiagnostics diag;
  errno = 0;
  TiffPtr t = open_for_writing(path, diag);
  if (!t) return {Errc::unavailable, write_failure(path, "create", errno, diag)};
  TIFF* tf = t.get();
  // On any failure below the partial file is closed and removed, so no truncated TIFF is left.
  auto fail = [&](const char* what) -> core::Status {
    const int err = errno;
    t.reset();
    std::error_code ec;
    std::filesystem::remove(path, ec);
    return {Errc::unavailable, write_failure(path, what, err, diag)};
  };
  TIFFSetField(tf, TIFFTAG_IMAGEWIDTH, static_cast<std::uint32_t>(image.cols));
  TIFFSetField(tf, TIFFTAG_IMAGELENGTH, static_cast<std::uint32_t>(image.rows));
  TIFFSetField(tf, TIFFTAG_BITSPERSAMPLE, static_cast<std::uint16_t>(bits));
  TIFFSetField(tf, TIFFTAG_SAMPLESPERPIXEL, static_cast<std::uint16_t>(1));
  TIFFSetField(tf, TIFFTAG_SAMPLEFORMAT, static_cast<std::uint16_t>(format));
  TIFFSetField(tf, TIFFTAG_PHOTOMETRIC, PHOTOMETRIC_MINISBLACK);
  TIFFSetField(tf, TIFFTAG_PLANARCONFIG, PLANARCONFIG_CONTIG);
  TIFFSetField(tf, TIFFTAG_COMPRESSION, COMPRESSION_NONE);
  TIFFSetField(tf, TIFFTAG_ROWSPERSTRIP, static_cast<std::uint32_t>(image.rows));
  TIFFSetField(tf, TIFFTAG_SOFTWARE, "semservo");
  if (pixel_size_nm > 0) {
    // ImageJ convention: ResolutionUnit NONE with unit=micron in the description; resolution in
    // pixels per micron.
    const float px_per_um = static_cast<float>(1000.0 / pixel_size_nm);
    TIFFSetField(tf, TIFFTAG_RESOLUTIONUNIT, RESUNIT_NONE);
    TIFFSetField(tf, TIFFTAG_XRESOLUTION, px_per_um);
    TIFFSetField(tf, TIFFTAG_YRESOLUTION, px_per_um);
  }
  json meta = metadata.is_object() ? metadata : json::object();
  if (pixel_size_nm > 0) meta["pixel_size_nm"] = pixel_size_nm;
  const std::string desc = description_for(image, pixel_size_nm, meta);
  TIFFSetField(tf, TIFFTAG_IMAGEDESCRIPTION, desc.c_str());
  cv::Mat m = image.isContinuous() ? image : image.clone();
  errno = 0;
  for (int y = 0; y < m.rows; ++y) {
    if (TIFFWriteScanline(tf, const_cast<uchar*>(m.ptr(y)), static_cast<std::uint32_t>(y), 0) < 0)
      return fail("write");
  }
  // The single strip is flushed here, so this is where a full disk shows up.
  if (!TIFFWriteDirectory(tf) || !diag.error.empty()) return fail("write");
  t.reset();
  return {};
}

core::Status write_frame_tiff(const std::string& path, const core::Frame& frame, int bits,
                              const json& extra) {
  if (bits == 0) bits = frame.image.depth() == CV_16U ? 16 : 8;
  if (bits != 8 && bits != 16)
    return {Errc::invalid_argument, fmt::format("TIFF bit depth {} is not 8 or 16", bits)};
  cv::Mat out;
  if (frame.image.depth() == CV_8U && bits == 16)
    frame.image.convertTo(out, CV_16U, 257.0);
  else if (frame.image.depth() == CV_16U && bits == 8)
    frame.image.convertTo(out, CV_8U, 1.0 / 257.0);
  else if (frame.image.depth() == CV_8U || frame.image.depth() == CV_16U)
    out = frame.image;
  else
    return {Errc::invalid_argument,
            fmt::format("{}: frame pixels are neither 8- nor 16-bit", path)};
  json meta = header_to_json(frame.header);
  meta["file_bit_depth"] = bits;
  json all{{"frame", meta}};
  if (!extra.is_null()) all["extra"] = extra;
  return write_tiff(path, out, frame.header.pixel_size_nm, all);
}

core::Status write_png(const std::string& path, const cv::Mat& image) {
  std::vector<uchar> bytes;
  try {
    if (image.empty() || !cv::imencode(".png", image, bytes))
      return Error(Errc::invalid_argument,
                   fmt::format("cannot write {}: the image cannot be encoded as PNG", path));
  } catch (const cv::Exception& e) {
    return Error(Errc::invalid_argument, fmt::format("cannot write {}: {}", path, e.what()));
  }
  errno = 0;
  std::ofstream f(path, std::ios::binary);
  const auto reason = [](int err) { return err != 0 ? std::strerror(err) : "write failed"; };
  if (!f) return Error(Errc::unavailable, fmt::format("cannot write {}: {}", path, reason(errno)));
  f.write(reinterpret_cast<const char*>(bytes.data()), static_cast<std::streamsize>(bytes.size()));
  f.close();
  if (!f) {
    const int err = errno;
    std::error_code ec;
    std::filesystem::remove(path, ec);
    return Error(Errc::unavailable, fmt::format("cannot write {}: {}", path, reason(err)));
  }
  return {};
}

core::Status write_float_tiff(const std::string& path, const cv::Mat& image, double pixel_size_nm,
                              const json& metadata) {
  if (image.type() != CV_32FC1)
    return {Errc::invalid_argument,
            fmt::format("{}: write_float_tiff needs a CV_32FC1 image", path)};
  return write_tiff(path, image, pixel_size_nm, metadata);
}

core::Result<cv::Mat> read_image(const std::string& path) {
  std::error_code fec;
  if (!std::filesystem::exists(path, fec))
    return Error{Errc::not_found, fmt::format("{}: no such file", path)};
  if (std::filesystem::is_directory(path, fec))
    return Error{Errc::invalid_argument, fmt::format("{}: is a directory", path)};
  cv::Mat m;
  try {
    m = cv::imread(path, cv::IMREAD_ANYDEPTH | cv::IMREAD_ANYCOLOR);
  } catch (const cv::Exception& e) {
    return Error{Errc::invalid_argument,
                 fmt::format("{}: cannot read as an image ({})", path, e.what())};
  }
  if (m.empty())
    return Error{
        Errc::invalid_argument,
        fmt::format("{}: cannot read as an image (not a PNG or TIFF that OpenCV can decode)",
                    path)};
  if (m.channels() == 3)
    cv::cvtColor(m, m, cv::COLOR_BGR2GRAY);
  else if (m.channels() == 4)
    cv::cvtColor(m, m, cv::COLOR_BGRA2GRAY);
  if (m.depth() != CV_8U && m.depth() != CV_16U && m.depth() != CV_32F)
    return Error{Errc::invalid_argument,
                 fmt::format("{}: pixel depth {} is not 8-bit, 16-bit or float", path, m.depth())};
  return m;
}

core::Result<TiffInfo> read_tiff_info(const std::string& path) {
  quiet_libtiff();
  TiffPtr t(TIFFOpen(path.c_str(), "r"));
  if (!t) return Error{Errc::not_found, fmt::format("cannot open {} as TIFF", path)};
  TiffInfo info;
  std::uint32_t w = 0, h = 0;
  std::uint16_t bits = 0, fmt_ = SAMPLEFORMAT_UINT, unit = RESUNIT_NONE;
  TIFFGetField(t.get(), TIFFTAG_IMAGEWIDTH, &w);
  TIFFGetField(t.get(), TIFFTAG_IMAGELENGTH, &h);
  TIFFGetFieldDefaulted(t.get(), TIFFTAG_BITSPERSAMPLE, &bits);
  TIFFGetFieldDefaulted(t.get(), TIFFTAG_SAMPLEFORMAT, &fmt_);
  TIFFGetFieldDefaulted(t.get(), TIFFTAG_RESOLUTIONUNIT, &unit);
  info.width = static_cast<int>(w);
  info.height = static_cast<int>(h);
  info.bits = bits;
  info.is_float = fmt_ == SAMPLEFORMAT_IEEEFP;
  char* desc = nullptr;
  if (TIFFGetField(t.get(), TIFFTAG_IMAGEDESCRIPTION, &desc) && desc) info.description = desc;
  std::string desc_unit;
  std::istringstream lines(info.description);
  for (std::string line; std::getline(lines, line);) {
    if (line.rfind("unit=", 0) == 0) desc_unit = line.substr(5);
    if (line.rfind("semservo=", 0) == 0)
      info.metadata = json::parse(line.substr(9), nullptr, false);
  }
  if (info.metadata.is_discarded()) info.metadata = nullptr;
  float xres = 0;
  if (TIFFGetField(t.get(), TIFFTAG_XRESOLUTION, &xres) && xres > 0) {
    if (unit == RESUNIT_NONE &&
        (desc_unit == "micron" || desc_unit == "um" || desc_unit == "\xC2\xB5m"))
      info.pixel_size_nm = 1000.0 / xres;
    else if (unit == RESUNIT_CENTIMETER)
      info.pixel_size_nm = 1e7 / xres;
    else if (unit == RESUNIT_INCH)
      info.pixel_size_nm = 2.54e7 / xres;
  }
  return info;
}

core::Result<core::FramePtr> read_frame_tiff(const std::string& path) {
  auto info = read_tiff_info(path);
  if (!info) return info.error();
  auto img = read_image(path);
  if (!img) return img.error();
  if (img->depth() != CV_8U && img->depth() != CV_16U)
    return Error{Errc::invalid_argument, fmt::format("{}: not an 8- or 16-bit frame", path)};
  auto f = std::make_shared<core::Frame>();
  if (info->metadata.is_object() && info->metadata.contains("frame"))
    f->header = header_from_json(info->metadata["frame"]);
  f->header.width = img->cols;
  f->header.height = img->rows;
  f->header.bit_depth = img->depth() == CV_16U ? 16 : 8;
  if (f->header.pixel_size_nm <= 0) f->header.pixel_size_nm = info->pixel_size_nm;
  f->image = std::move(img).value();
  return core::FramePtr(std::move(f));
}

}  // namespace semservo::io

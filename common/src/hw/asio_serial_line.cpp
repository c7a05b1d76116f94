// SerialLine over Boost.Asio's serial_port (the read/write loop: asio_stream_line.hpp).
#include <termios.h>

#include <boost/asio/serial_port.hpp>

#include "asio_stream_line.hpp"

namespace semservo::hw {
namespace {

namespace asio = boost::asio;
using core::Errc;

class AsioSerialLine final : public detail::AsioStreamLine<asio::serial_port> {
 public:
  AsioSerialLine(std::string path, SerialConfig config)
      : AsioStreamLine(std::move(path)), config_(config) {}

  core::Status open() override {
    if (stream_.is_open()) return {};
    boost::system::error_code ec;
    stream_.open(path_, ec);
    if (ec) return {Errc::unavailable, fmt::format("cannot open {}: {}", path_, ec.message())};
    using sp = asio::serial_port_base;
    sp::parity::type parity = config_.parity == Parity::odd    ? sp::parity::odd
                              : config_.parity == Parity::even ? sp::parity::even
                                                               : sp::parity::none;
    sp::flow_control::type flow = config_.flow == FlowControl::software ? sp::flow_control::software
                                  : config_.flow == FlowControl::hardware
                                      ? sp::flow_control::hardware
                                      : sp::flow_control::none;
    sp::stop_bits::type stop = config_.stop_bits == 2 ? sp::stop_bits::two : sp::stop_bits::one;
    stream_.set_option(sp::baud_rate(config_.baud), ec);
    if (!ec) stream_.set_option(sp::character_size(config_.data_bits), ec);
    if (!ec) stream_.set_option(sp::parity(parity), ec);
    if (!ec) stream_.set_option(sp::stop_bits(stop), ec);
    if (!ec) stream_.set_option(sp::flow_control(flow), ec);
    if (ec) {
      boost::system::error_code ignored;
      stream_.close(ignored);
      return {Errc::unavailable, fmt::format("cannot configure {}: {}", path_, ec.message())};
    }
    pending_.clear();
    return {};
  }

  void discard_input() override {
    pending_.clear();
    if (stream_.is_open()) ::tcflush(stream_.native_handle(), TCIFLUSH);
  }

 private:
  SerialConfig config_;
};

}  // namespace

std::unique_ptr<SerialLine> make_asio_serial_line(std::string path, SerialConfig config) {
  return std::make_unique<AsioSerialLine>(std::move(path), config);
}

}  // namespace semservo::hw

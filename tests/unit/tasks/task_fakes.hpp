#pragma once
// Test doubles for the task runner: a frame source with known SNR and a slow piezo stage.
#include <atomic>
#include <cmath>
#include <mutex>
#include <random>
#include <thread>

#include <opencv2/imgproc.hpp>

#include "semservo/hw/stage.hpp"
#include "semservo/tasks/task.hpp"

namespace semservo::test {

/// Frames of a smooth pattern with signal std `signal_std` plus Gaussian noise `noise_std`,
/// one every `period`. Ground truth SNR = 20 log10(signal_std / noise_std).
class StubFrameSource final : public tasks::FrameSource {
 public:
  double signal_std = 40, noise_std = 4;
  std::chrono::milliseconds period{5};
  std::atomic<std::uint64_t> generation{0};
  std::atomic<int> set_calls{0};

  core::FramePtr latest() override {
    std::lock_guard l(m_);
    return last_;
  }
  core::Result<core::FramePtr> wait_frame(std::uint64_t after, std::uint64_t min_gen,
                                          std::chrono::milliseconds timeout,
                                          std::stop_token) override {
    std::this_thread::sleep_for(std::min(period, timeout));
    std::lock_guard l(m_);
    auto f = std::make_shared<core::Frame>();
    f->header.sequence = ++seq_;
    f->header.width = 128;
    f->header.height = 128;
    f->header.bit_depth = 8;
    f->header.pixel_size_nm = 5;
    f->header.settings_generation = generation.load();
    cv::Mat base(128, 128, CV_32F);
    for (int r = 0; r < 128; ++r)
      for (int c = 0; c < 128; ++c)
        base.at<float>(r, c) = static_cast<float>(std::sin(c * 0.07) * std::cos(r * 0.05));
    cv::Scalar mean, sd;
    cv::meanStdDev(base, mean, sd);
    base = (base - mean[0]) * (signal_std / sd[0]) + 128.0;
    cv::Mat noise(128, 128, CV_32F);
    cv::randn(noise, 0, noise_std);
    cv::Mat img;
    cv::Mat(base + noise).convertTo(img, CV_8U);
    f->image = img;
    last_ = f;
    if (f->header.sequence <= after || f->header.settings_generation < min_gen) {
      return core::Error(core::Errc::timeout, "no fresh frame yet");
    }
    return core::FramePtr(f);
  }
  core::Result<double> get_param(const std::string&) override { return 0.0; }
  core::Result<tasks::ParamChange> set_param(const std::string&, double v) override {
    ++set_calls;
    std::lock_guard l(m_);
    return tasks::ParamChange{v, seq_ + 2, ++generation};
  }

 private:
  std::mutex m_;
  std::uint64_t seq_ = 0;
  core::FramePtr last_;
};

/// A three-axis piezo stage whose every voltage command takes `command_time`.
class StubPiezoStage final : public hw::PiezoStage {
 public:
  std::chrono::milliseconds command_time{10};
  std::atomic<int> commands{0};
  hw::DeviceState state_ = hw::DeviceState::disconnected;
  std::array<double, 3> v_{0, 0, 0};
  mutable std::mutex m_;

  std::string name() const override { return "StubPiezoStage"; }
  core::Status connect() override {
    state_ = hw::DeviceState::connected;
    return {};
  }
  core::Status enable() override {
    state_ = hw::DeviceState::enabled;
    return {};
  }
  core::Status disable() override {
    state_ = hw::DeviceState::connected;
    return {};
  }
  void disconnect() override { state_ = hw::DeviceState::disconnected; }
  hw::DeviceState state() const override { return state_; }
  int axis_count() const override { return 3; }
  core::Result<double> move_to_um(int axis, double um) override {
    return set_voltage_v(axis, um / 0.8);
  }
  core::Result<double> position_um(int axis) override { return voltage(axis) * 0.8; }
  hw::RangeUm limits_um(int) const override { return {0, 100}; }
  core::Result<double> set_voltage_v(int axis, double v) override {
    if (state_ != hw::DeviceState::enabled)
      return core::Error(core::Errc::failed_precondition, "not enabled");
    std::this_thread::sleep_for(command_time);
    ++commands;
    std::lock_guard l(m_);
    v_[axis] = v;
    return v;
  }
  core::Result<double> voltage_v(int axis) override { return voltage(axis); }
  core::Result<std::array<double, 3>> measure_v() override {
    std::lock_guard l(m_);
    return v_;
  }
  hw::VoltageLimits limits_v(int) const override { return {-20, 130, 10}; }
  core::Status set_closed_loop(int, bool) override { return {}; }
  double voltage(int axis) const {
    std::lock_guard l(m_);
    return v_[axis];
  }
};

}  // namespace semservo::test

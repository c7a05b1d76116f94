#include "semservo/image_server/fake_devices_host.hpp"

#include <filesystem>
#include <fstream>

#include <nlohmann/json.hpp>

#include "semservo/hw/fake_daq.hpp"
#include "semservo/hw/fake_mm3a.hpp"
#include "semservo/hw/fake_nv40.hpp"
#include "semservo/hw/fake_remcon32.hpp"
#include "semservo/hw/serial_daq.hpp"
#include "semservo/sim/plants.hpp"
#include "semservo/sim/world.hpp"

namespace semservo::image_server {

struct FakeDevicesHost::Impl {
  std::shared_ptr<sim::World> world;
  std::unique_ptr<hw::FakeNv40> nv40;
  std::unique_ptr<hw::FakeMm3a> mm3a;
  std::unique_ptr<hw::FakeRemcon32> remcon;
  /// The FT-G32's USB-6008 wiring on the World's gripper, served over a pseudo-terminal.
  std::unique_ptr<hw::FakeSerialDaq> daq;
};

FakeDevicesHost::FakeDevicesHost(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
FakeDevicesHost::~FakeDevicesHost() { stop(); }

core::Result<std::unique_ptr<FakeDevicesHost>> FakeDevicesHost::start(
    std::shared_ptr<sim::World> world, const std::string& dir) {
  using core::Errc;
  using core::Error;
  if (!world) {
    return Error(Errc::failed_precondition, "fake devices need the sim backend (--backend sim)");
  }
  auto impl = std::make_unique<Impl>();
  impl->world = world;
  impl->nv40 = std::make_unique<hw::FakeNv40>(std::make_shared<sim::SimPiezoPlant>(world));
  impl->mm3a = std::make_unique<hw::FakeMm3a>(std::make_shared<sim::SimManipulatorPlant>(world));
  if (auto st = impl->nv40->start(); st) {
    return Error(st.code, "fake NV 40/3: " + st.message());
  }
  if (auto st = impl->mm3a->start(); st) {
    return Error(st.code, "fake MM3A: " + st.message());
  }
  impl->daq = std::make_unique<hw::FakeSerialDaq>(
      std::make_shared<hw::FakeDaq>(std::make_shared<sim::SimGripperPlant>(world)));
  if (auto st = impl->daq->start(); st) {
    return Error(st.code, "fake DAQ bridge: " + st.message());
  }
  impl->remcon = std::make_unique<hw::FakeRemcon32>(std::make_shared<sim::WorldColumnPlant>(world));
  if (auto st = impl->remcon->start(); st) {
    return Error(st.code, "fake RemCon32: " + st.message());
  }
  if (!dir.empty()) {
    std::error_code ec;
    std::filesystem::create_directories(dir, ec);
    if (ec) return Error(Errc::unavailable, "cannot create " + dir + ": " + ec.message());
    const auto path = std::filesystem::path(dir) / "devices.json";
    const auto tmp = std::filesystem::path(dir) / "devices.json.tmp";
    if (auto st = impl->remcon->link_at((std::filesystem::path(dir) / "remcon").string()); st)
      return Error(st.code, "fake RemCon32: " + st.message());
    nlohmann::json j{{"nv40", impl->nv40->device_path()},
                     {"mm3a", impl->mm3a->device_path()},
                     {"remcon", impl->remcon->device_path()},
                     {"daq", impl->daq->device_path()}};
    {
      std::ofstream f(tmp);
      f << j.dump(2) << "\n";
      if (!f) return Error(Errc::unavailable, "cannot write " + tmp.string());
    }
    std::filesystem::rename(tmp, path, ec);  // readers never see a half-written file
    if (ec) return Error(Errc::unavailable, "cannot write " + path.string() + ": " + ec.message());
  }
  return std::unique_ptr<FakeDevicesHost>(new FakeDevicesHost(std::move(impl)));
}

std::string FakeDevicesHost::nv40_path() const { return impl_->nv40->device_path(); }
std::string FakeDevicesHost::mm3a_path() const { return impl_->mm3a->device_path(); }
std::string FakeDevicesHost::remcon_path() const { return impl_->remcon->device_path(); }
std::string FakeDevicesHost::daq_path() const { return impl_->daq->device_path(); }

void FakeDevicesHost::stop() {
  if (!impl_) return;
  if (impl_->nv40) impl_->nv40->stop();
  if (impl_->mm3a) impl_->mm3a->stop();
  if (impl_->remcon) impl_->remcon->stop();
  if (impl_->daq) impl_->daq->stop();
}

}  // namespace semservo::image_server

#pragma once
/// Fake serial devices hosted by the image server on the simulator backend: a fake NV 40/3 and
/// a fake MM3A on pseudo-terminals, wired to the same sim::World that renders the frames, so a
/// control server driving the "stage" on the printed PTY moves the specimen under the beam.
/// A fake Zeiss RemCon32 column acts on the World's column parameters the same way, and the
/// FT-G32 gripper's DAQ (a fake USB-6008 on the World's jaws and force sensor) is served in
/// hw::SerialDaq's protocol, so a control server's gripper closes the simulated jaws.
#include <memory>
#include <string>

#include "semservo/core/error.hpp"

namespace semservo::sim {
class World;
}

namespace semservo::image_server {

/// Owns the hosted fakes; stops them on destruction. Not copyable.
class FakeDevicesHost {
 public:
  /// Starts the fakes on `world` and, when `dir` is not empty, writes `dir/devices.json`
  /// ({"nv40": "/dev/pts/N", "mm3a": "/dev/pts/M", "remcon": "/dev/pts/K", "daq": "/dev/pts/L"})
  /// and the symlink
  /// `dir/remcon` to the RemCon32 fake (so `--column remcon:DIR/remcon` finds it), creating
  /// `dir` if needed. Errors name
  /// the device or the file that failed.
  static core::Result<std::unique_ptr<FakeDevicesHost>> start(std::shared_ptr<sim::World> world,
                                                              const std::string& dir);
  ~FakeDevicesHost();
  FakeDevicesHost(const FakeDevicesHost&) = delete;
  FakeDevicesHost& operator=(const FakeDevicesHost&) = delete;

  std::string nv40_path() const;
  std::string mm3a_path() const;
  std::string remcon_path() const;
  /// The FT-G32 gripper's DAQ on the World, in hw::SerialDaq's protocol (gripper = "serial-daq").
  std::string daq_path() const;
  /// Closes the pseudo-terminals (drivers see a hang-up).
  void stop();

 private:
  struct Impl;
  explicit FakeDevicesHost(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace semservo::image_server

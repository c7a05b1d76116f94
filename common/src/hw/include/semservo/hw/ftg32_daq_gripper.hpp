#pragma once
/// FemtoTools FT-G32 force-sensing microgripper driven through a DAQ (NI USB-6008 in the thesis):
/// one analog output sets the actuation voltage, one analog input reads the force sensor.
///
/// Model (assumptions, the datasheet was not available; the simulator uses the same): the jaws
/// are open (about 30 um, thesis 2.3) at rest and the comb drive closes them,
/// opening = max_opening_um * (1 - (V / max_actuation_v)^2); the DAQ output (0..5 V) drives the
/// actuation through an amplifier of gain `amplifier_gain`; the force sensor is linear,
/// force_un = (V_sensor - offset_v) / sensor_v_per_un.
#include <memory>

#include "semservo/hw/daq.hpp"
#include "semservo/hw/device_driver.hpp"
#include "semservo/hw/gripper.hpp"

namespace semservo::hw {

struct FtG32Config {
  int actuation_ao_channel = 0;
  int force_ai_channel = 0;
  double amplifier_gain = 30.0;    ///< actuation V per DAQ V (USB-6008 AO spans 0..5 V)
  double max_actuation_v = 150.0;  ///< fully closed
  double max_opening_um = 30.0;
  double sensor_v_per_un = 0.02;
  double sensor_offset_v = 0.0;  ///< updated by tare()
};

/// Connecting opens the DAQ and reads the force sensor once; enabling sends nothing.
/// Thread safety: none; one owner drives the gripper.
class FtG32DaqGripper final : public DeviceDriver<Gripper> {
 public:
  FtG32DaqGripper(std::shared_ptr<Daq> daq, FtG32Config config = {});
  ~FtG32DaqGripper() override;

  std::string name() const override;

  core::Result<double> set_opening_um(double opening_um) override;
  double commanded_opening_um() const override;
  double max_opening_um() const override { return config_.max_opening_um; }
  core::Result<double> set_actuation_v(double voltage_v) override;
  core::Result<double> force_sensor_v() override;
  core::Result<double> force_un() override;
  /// Takes the current sensor reading as zero force (call with nothing between the jaws).
  core::Status tare();

 private:
  core::Status open_link() override;
  void close_link() override;
  core::Status handshake() override;

  core::Error pass(const core::Error& daq_error) const;  ///< DAQ errors already name the DAQ
  std::shared_ptr<Daq> daq_;
  FtG32Config config_;
  double actuation_v_ = 0;
};

}  // namespace semservo::hw

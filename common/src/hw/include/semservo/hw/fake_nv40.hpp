#pragma once
/// A fake piezosystem jena NV 40/3 amplifier speaking its serial dialect on a pseudo-terminal
/// (CR-terminated ASCII; `setk`, `set`, `rk`, `measure`, `ERR?`, `chloop`/`cloop`, `ver`).
/// Set commands are silent and latch errors for `ERR?`, as the EPICS driver expects.
#include <array>
#include <memory>
#include <string>

#include "semservo/hw/plants.hpp"
#include "semservo/hw/pty_fake_device.hpp"

namespace semservo::hw {

class FakeNv40 final : public PtyFakeDevice {
 public:
  struct Options {
    double min_v = -20.0;  ///< the amplifier's own output range
    double max_v = 130.0;
    bool closed_loop_capable =
        false;            ///< NV 40/3 CLE with sensors (the thesis' TRITOR is open loop)
    bool prompt = false;  ///< prefix replies with the "NV403CL>" prompt
  };
  explicit FakeNv40(std::shared_ptr<PiezoPlant> plant);
  FakeNv40(std::shared_ptr<PiezoPlant> plant, Options options);
  ~FakeNv40() override;

  /// Whether remote control is on for a channel (inspection for tests).
  bool remote(int channel) const;
  bool closed_loop(int channel) const;

 protected:
  std::optional<std::string> handle_request(const std::string& request) override;

 private:
  std::optional<std::string> reply(std::string r) const;
  void latch(std::string error_text) { error_ = std::move(error_text); }
  std::shared_ptr<PiezoPlant> plant_;
  Options options_;
  std::array<bool, 3> remote_{};
  std::array<bool, 3> closed_{};
  std::string error_;  ///< empty: no error
};

}  // namespace semservo::hw

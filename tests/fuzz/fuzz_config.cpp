/// Fuzzes the TOML configuration loaders: the bytes are written to a file and read by the shared
/// loader (auth::load_config: [auth], [client], [runs], [dashboard], [devices], [tasks.*]) and by
/// both daemons' loaders ([image_server]/[scan] and [control_server]). Invariants: no crash, no
/// exception escapes, every refusal carries a message naming what was wrong.
#include <cstdint>
#include <string>

#include "fuzz_common.hpp"
#include "semservo/auth/config.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/image_server/image_server.hpp"

using namespace semservo;

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const std::string path = fuzz::write_scratch("semservo.toml", data, size);
  if (auto c = auth::load_config(path); !c) {
    if (c.error().message().empty()) fuzz::fail("auth::load_config refused without a reason");
  }
  image_server::ImageServerOptions io;
  if (auto st = image_server::load_config(path, io)) {
    if (st.message().empty()) fuzz::fail("image_server::load_config refused without a reason");
  }
  control_server::ControlServerOptions co;
  if (auto st = control_server::load_config(path, co)) {
    if (st.message().empty()) fuzz::fail("control_server::load_config refused without a reason");
  }
  return 0;
}

/// Fuzzes the TOML configuration loader: the bytes are written to a file and read by the one
/// loader of every table (config::load_config: the key schema, [scan], [tasks.*], [sim]), and a
/// configuration it accepts is applied by both daemons and printed and loaded back. Invariants:
/// no crash, no exception escapes, every refusal carries a message naming what was wrong, and
/// what --print-config prints loads back.
#include <cstdint>
#include <string>

#include "fuzz_common.hpp"
#include "semservo/config/config.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/image_server/image_server.hpp"

using namespace semservo;

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const std::string path = fuzz::write_scratch("semservo.toml", data, size);
  auto c = config::load_config(path);
  if (!c) {
    if (c.error().message().empty()) fuzz::fail("config::load_config refused without a reason");
    return 0;
  }
  image_server::ImageServerOptions io;
  if (auto st = image_server::apply_config(*c, io)) {
    if (st.message().empty()) fuzz::fail("image_server::apply_config refused without a reason");
  }
  control_server::ControlServerOptions co;
  if (auto st = control_server::apply_config(*c, co)) {
    if (st.message().empty()) fuzz::fail("control_server::apply_config refused without a reason");
  }
  const std::string text = config::print_config(*c);
  const std::string printed = fuzz::write_scratch(
      "printed.toml", reinterpret_cast<const std::uint8_t*>(text.data()), text.size());
  if (auto back = config::load_config(printed); !back)
    fuzz::fail("the printed configuration does not load: " + back.error().message());
  return 0;
}

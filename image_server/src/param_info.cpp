#include "param_info.hpp"

#include <cstdint>

namespace semservo::image_server {

void param_info(const hw::ParamSpec& spec, double value, semservo::v1::ParamInfo& out) {
  out.set_name(spec.name);
  out.set_unit(spec.unit);
  if (spec.integer)
    out.mutable_value()->set_integer(static_cast<std::int64_t>(value));
  else
    out.mutable_value()->set_number(value);
  out.set_min(spec.min);
  out.set_max(spec.max);
  out.set_description(spec.description);
  out.clear_allowed();
  for (double a : spec.allowed) out.add_allowed(a);
}

}  // namespace semservo::image_server

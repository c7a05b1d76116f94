#pragma once
/// The wire form of a SEM parameter: joins the scan controller's ParamSpec (hw) with the
/// protocol's ParamInfo (proto), here in the image server, the one place that serves both.
#include "semservo/hw/scan_controller.hpp"
#include "semservo/v1/params.pb.h"

namespace semservo::image_server {

/// ParamInfo for a spec and current value.
void param_info(const hw::ParamSpec& spec, double value, semservo::v1::ParamInfo& out);

}  // namespace semservo::image_server

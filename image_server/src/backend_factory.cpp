#include <stdexcept>

#include "semservo/image_server/backend.hpp"

namespace semservo::image_server {

Backend make_backend(const BackendOptions& opts) {
  if (opts.kind == "synthetic") return make_synthetic_backend(opts);
  throw std::invalid_argument("unknown backend '" + opts.kind + "' (choose synthetic or sim)");
}

}  // namespace semservo::image_server

#pragma once
// Where the third-party Artimagen image sets are: ../shared/artimagen-dev beside the source tree
// (SEMSERVO_SOURCE_DIR, which ctest sets; the working directory otherwise).
#include <cstdlib>
#include <filesystem>
#include <string>

namespace semservo::test {

/// The folder of one Artimagen set ("snr", "snr-lines", "focus", ...; "" for the root).
inline std::filesystem::path artimagen_dir(const std::string& set = "") {
  const char* src = std::getenv("SEMSERVO_SOURCE_DIR");
  const std::filesystem::path root =
      src ? std::filesystem::path(src) : std::filesystem::current_path();
  const std::filesystem::path dir = root / ".." / "shared" / "artimagen-dev";
  return set.empty() ? dir : dir / set;
}

}  // namespace semservo::test

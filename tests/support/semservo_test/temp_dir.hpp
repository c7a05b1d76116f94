#pragma once
// A fresh folder under the temporary directory, removed with everything in it at scope exit.
#include <unistd.h>

#include <filesystem>
#include <string>

namespace semservo::test {

struct TempDir {
  std::filesystem::path path;
  /// DIR/semservo-KIND-PID-N
  explicit TempDir(const std::string& kind) {
    static int n = 0;
    path = std::filesystem::temp_directory_path() /
           ("semservo-" + kind + "-" + std::to_string(::getpid()) + "-" + std::to_string(++n));
    std::filesystem::remove_all(path);
    std::filesystem::create_directories(path);
  }
  ~TempDir() { std::filesystem::remove_all(path); }
  TempDir(const TempDir&) = delete;
  TempDir& operator=(const TempDir&) = delete;
};

}  // namespace semservo::test

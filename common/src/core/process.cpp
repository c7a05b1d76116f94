#include "semservo/core/process.hpp"

#include <cstdlib>
#include <string>

#if defined(__GLIBC__)
#include <malloc.h>
#endif
#if defined(__linux__)
#include <pthread.h>
#endif

namespace semservo::core {

void limit_malloc_arenas() {
#if defined(__GLIBC__)
  if (std::getenv("MALLOC_ARENA_MAX") == nullptr) ::mallopt(M_ARENA_MAX, 2);
#endif
}

void name_this_thread(std::string_view name) {
#if defined(__linux__)
  const std::string n(name.substr(0, 15));
  ::pthread_setname_np(::pthread_self(), n.c_str());
#else
  (void)name;
#endif
}

void release_free_memory() {
#if defined(__GLIBC__)
  ::malloc_trim(0);
#endif
}

}  // namespace semservo::core

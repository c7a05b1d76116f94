#pragma once
// Process-wide settings the daemons apply at start-up.

#include <string_view>

namespace semservo::core {

/// Names the calling thread (Linux keeps the first 15 characters), so `top -H`, `perf sched`
/// and debuggers tell the network, acquisition and task threads apart. A no-op elsewhere.
void name_this_thread(std::string_view name);

/// Caps glibc's malloc arenas (2 unless MALLOC_ARENA_MAX is set in the environment). The daemons
/// start a thread per task run and per network role; glibc hands threads up to 8 arenas per core
/// and keeps freed pages in each, so resident memory crept up run after run although the heap
/// in use stayed near 12 MB (soak, 4 min: +12 % resident with the default, +1.8 % with 2
/// arenas, 113 -> 78 MB). Call first thing in main(), before any thread starts. A no-op on
/// other C libraries.
void limit_malloc_arenas();

/// Hands the free pages malloc keeps inside its arenas back to the system (glibc's
/// malloc_trim(0), which also releases whole free pages in the middle of an arena, not only at
/// its top). Call after a burst of large short-lived allocations, such as the end of a task run.
/// A no-op on other C libraries.
void release_free_memory();

}  // namespace semservo::core

# SEMSERVO_FUZZ=ON: instrument every target for libFuzzer with ASan and UBSan (clang only), so
# the fuzz targets in tests/fuzz get coverage feedback from the libraries they exercise.
# Use a build directory of its own (scripts/fuzz uses build-fuzz).
# clang 16 or newer: the tree captures structured bindings in lambdas (C++20), which clang 14
# rejects; Debian 12 ships clang-16 and libclang-rt-16-dev (scripts/install-deps installs them).
if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang" OR CMAKE_CXX_COMPILER_VERSION VERSION_LESS 16)
  message(FATAL_ERROR "SEMSERVO_FUZZ needs clang 16 or newer with libFuzzer: configure with "
                      "-DCMAKE_CXX_COMPILER=clang++-16 -DCMAKE_C_COMPILER=clang-16 "
                      "(Debian 12: apt-get install clang-16 libclang-rt-16-dev)")
endif()
# -fno-sanitize=function: the function-type check breaks code generation for coroutines in
# some clang versions ("Cannot represent a difference across sections") and adds little here.
add_compile_options(-fsanitize=fuzzer-no-link,address,undefined -fno-sanitize-recover=undefined
                    -fno-sanitize=function -fno-omit-frame-pointer -g)
add_link_options(-fsanitize=address,undefined)

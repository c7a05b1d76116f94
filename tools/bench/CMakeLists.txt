find_package(benchmark REQUIRED)
# One benchmark program per area; scripts/bench runs them all and writes docs/performance.md.
# SMOKE_FILTER keeps each program's smoke test (ctest -L bench_smoke) to a few seconds.
semservo_add_benchmark(bench_quality SOURCES bench_quality.cpp DEPS semservo::vision)
semservo_add_benchmark(bench_registration SOURCES bench_registration.cpp DEPS semservo::vision SMOKE_FILTER "-(/2048|Akaze|Sift|FastBrief|Consensus|LogPolar_PerFrame)")
semservo_add_benchmark(bench_streaming SOURCES bench_streaming.cpp DEPS semservo::image_server semservo::control_server semservo::task_service semservo::client SMOKE_FILTER "/512/512/8/|SleepWake")
semservo_add_benchmark(bench_focus SOURCES bench_focus.cpp DEPS semservo::control semservo::vision SMOKE_FILTER "-/11")
semservo_add_benchmark(bench_sim SOURCES bench_sim.cpp DEPS semservo::sim SMOKE_FILTER "-(/2048|Akaze|Sift|FastBrief|Consensus|LogPolar_PerFrame)")
semservo_add_benchmark(bench_kernels_sizes SOURCES bench_kernels_sizes.cpp DEPS semservo::vision semservo::control opencv_imgproc SMOKE_FILTER "/512($|/)")
semservo_add_benchmark(bench_loop SOURCES bench_loop.cpp DEPS semservo::image_server semservo::control_server semservo::task_service semservo::control semservo::vision semservo::hw SMOKE_FILTER "/512/")
semservo_add_benchmark(bench_scan SOURCES bench_scan.cpp DEPS semservo::scan opencv_core)

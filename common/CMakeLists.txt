# One library per module; each links only what it may use. Algorithms (vision, control) never
# link Boost.Asio, protobuf or device code.
add_subdirectory(src/core)      # semservo::core    frames, queues, clocks, errors, log
add_subdirectory(src/io)        # semservo::io      image files (TIFF/PNG), PLY, CSV
add_subdirectory(src/vision)    # semservo::vision  SNR, sharpness, registration, warp, focus stacks
add_subdirectory(src/control)   # semservo::control autofocus and servo laws, hysteresis models
add_subdirectory(src/scan)      # semservo::scan    external scan: waveform, pixel reducer, field calibration
add_subdirectory(src/hw)        # semservo::hw      device roles and serial drivers
add_subdirectory(src/sim)       # semservo::sim     the simulated SEM world and fake devices
add_subdirectory(src/net)       # semservo::net     framing, sessions, servers, auth
add_subdirectory(src/config)    # semservo::config  the TOML configuration: key schema, load, print
add_subdirectory(src/auth)      # semservo::auth    pre-shared keys, HMAC handshake, roles
add_subdirectory(src/runs)      # semservo::runs    run directories read back, "k=v" parameter text

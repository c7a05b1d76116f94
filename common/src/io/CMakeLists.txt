# semservo::io: image files (TIFF with ImageJ-readable pixel size and frame metadata, PNG),
# height maps as PLY, line plots as PNG, rectangles given as text.
semservo_add_library(io
  SOURCES
    image_file.cpp
    plot.cpp
    ply.cpp
    rect.cpp
  DEPS
    semservo::core
    opencv_core
    nlohmann_json::nlohmann_json
  PRIVATE_DEPS
    opencv_imgcodecs
    opencv_imgproc
    TIFF::TIFF
    fmt::fmt
)

// sharpness.cpp

// hysteresis.cpp

// snr.cpp

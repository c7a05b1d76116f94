// servo.cpp

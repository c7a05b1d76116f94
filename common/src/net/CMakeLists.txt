# semservo::net: see common/CMakeLists.txt

# semservo::vision: see common/CMakeLists.txt

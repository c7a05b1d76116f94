# semservo::sim: see common/CMakeLists.txt

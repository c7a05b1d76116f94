# semservo::io: see common/CMakeLists.txt

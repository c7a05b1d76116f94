# semservo::control: see common/CMakeLists.txt

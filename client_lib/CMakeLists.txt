# client_lib

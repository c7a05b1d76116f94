# control_server

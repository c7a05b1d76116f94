# control_server
add_subdirectory(tasks)  # semservo::tasks: task runner, run directories, built-in tasks

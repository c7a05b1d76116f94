set(SEMSERVO_PROTOS
  semservo/v1/status.proto
  semservo/v1/params.proto
  semservo/v1/frame.proto
  semservo/v1/task.proto
  semservo/v1/device.proto
  semservo/v1/envelope.proto
)
add_library(semservo_proto STATIC)
add_library(semservo::proto ALIAS semservo_proto)
set(_gen_dir ${CMAKE_CURRENT_BINARY_DIR})
set(_srcs)
foreach(p ${SEMSERVO_PROTOS})
  get_filename_component(_name ${p} NAME_WE)
  get_filename_component(_dir ${p} DIRECTORY)
  set(_cc ${_gen_dir}/${_dir}/${_name}.pb.cc)
  set(_h ${_gen_dir}/${_dir}/${_name}.pb.h)
  add_custom_command(
    OUTPUT ${_cc} ${_h}
    COMMAND protobuf::protoc --cpp_out=${_gen_dir} -I ${CMAKE_CURRENT_SOURCE_DIR} ${CMAKE_CURRENT_SOURCE_DIR}/${p}
    DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/${p} protobuf::protoc
    COMMENT "protoc ${p}")
  list(APPEND _srcs ${_cc})
endforeach()
target_sources(semservo_proto PRIVATE ${_srcs})
target_include_directories(semservo_proto PUBLIC ${_gen_dir})
# Hand-written helpers over the generated code (include/semservo/proto/), beside it.
configure_file(include/semservo/proto/task_state.hpp ${_gen_dir}/semservo/proto/task_state.hpp
               COPYONLY)
target_link_libraries(semservo_proto PUBLIC protobuf::libprotobuf)
set_target_properties(semservo_proto PROPERTIES POSITION_INDEPENDENT_CODE ON)

# Python bindings for the Python client (python3-protobuf from Debian).
set(_py_dir ${PROJECT_BINARY_DIR}/python)
set(_py_outs)
foreach(p ${SEMSERVO_PROTOS})
  get_filename_component(_name ${p} NAME_WE)
  list(APPEND _py_outs ${_py_dir}/semservo/v1/${_name}_pb2.py)
endforeach()
list(TRANSFORM SEMSERVO_PROTOS PREPEND ${CMAKE_CURRENT_SOURCE_DIR}/ OUTPUT_VARIABLE _abs_protos)
add_custom_command(
  OUTPUT ${_py_outs}
  COMMAND ${CMAKE_COMMAND} -E make_directory ${_py_dir}
  COMMAND protobuf::protoc --python_out=${_py_dir} -I ${CMAKE_CURRENT_SOURCE_DIR} ${_abs_protos}
  DEPENDS ${_abs_protos}
  COMMENT "protoc --python_out")
add_custom_target(semservo_proto_python ALL DEPENDS ${_py_outs})

# symscape_proto: the generated protobuf and gRPC code of the API, one static library linked by
# the server and the client. Sources: symscape/v1/*.proto (the API) and grpc/health/v1/health.proto
# (client stubs for the standard health service; the server side is built into gRPC).
file(GLOB SYMSCAPE_PROTO_FILES CONFIGURE_DEPENDS
     ${CMAKE_CURRENT_SOURCE_DIR}/symscape/v1/*.proto
     ${CMAKE_CURRENT_SOURCE_DIR}/grpc/health/v1/*.proto)

set(_gen_dir ${CMAKE_CURRENT_BINARY_DIR}/gen)
file(MAKE_DIRECTORY ${_gen_dir})
get_target_property(_grpc_cpp_plugin gRPC::grpc_cpp_plugin LOCATION)
if(TARGET protobuf::protoc)
  set(_protoc $<TARGET_FILE:protobuf::protoc>)
else()
  set(_protoc ${Protobuf_PROTOC_EXECUTABLE})
endif()

set(_generated)
foreach(_proto ${SYMSCAPE_PROTO_FILES})
  file(RELATIVE_PATH _rel ${CMAKE_CURRENT_SOURCE_DIR} ${_proto})
  string(REGEX REPLACE "\\.proto$" "" _stem ${_rel})
  set(_outs ${_gen_dir}/${_stem}.pb.cc ${_gen_dir}/${_stem}.pb.h
            ${_gen_dir}/${_stem}.grpc.pb.cc ${_gen_dir}/${_stem}.grpc.pb.h)
  add_custom_command(
    OUTPUT ${_outs}
    COMMAND ${_protoc} --proto_path=${CMAKE_CURRENT_SOURCE_DIR}
            --cpp_out=${_gen_dir} --grpc_out=${_gen_dir}
            --plugin=protoc-gen-grpc=${_grpc_cpp_plugin} ${_proto}
    DEPENDS ${_proto} ${SYMSCAPE_PROTO_FILES}
    COMMENT "protoc ${_rel}"
    VERBATIM)
  list(APPEND _generated ${_outs})
endforeach()

add_library(symscape_proto STATIC ${_generated})
add_library(symscape::proto ALIAS symscape_proto)
target_include_directories(symscape_proto SYSTEM PUBLIC ${_gen_dir})
target_link_libraries(symscape_proto PUBLIC gRPC::grpc++ protobuf::libprotobuf)
# Generated code: no warnings flags, no clang-tidy.
set_target_properties(symscape_proto PROPERTIES CXX_CLANG_TIDY "" POSITION_INDEPENDENT_CODE ON)

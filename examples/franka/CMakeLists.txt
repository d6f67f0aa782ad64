# The libfranka example: the exported torchvm controller in libfranka's torque-control callback.
#   python -m torchvm.export RUN --target franka --out controller
#   cmake -S examples/franka -B build -DTVM_EXPORT_DIR=$PWD/controller -DFranka_DIR=<libfranka's cmake dir>
#   cmake --build build && build/franka_vmc <robot-ip>
cmake_minimum_required(VERSION 3.15)
project(franka_vmc C CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(TVM_EXPORT_DIR "" CACHE PATH "the folder written by python -m torchvm.export RUN --target franka --out DIR")
if(NOT EXISTS "${TVM_EXPORT_DIR}/tvm_controller.h")
  message(FATAL_ERROR "TVM_EXPORT_DIR: no tvm_controller.h in '${TVM_EXPORT_DIR}' (export a run with --target franka)")
endif()

find_package(Franka REQUIRED)
add_subdirectory(${TVM_EXPORT_DIR} tvm_controller)

add_library(vmc_tick STATIC vmc_tick.c)
target_link_libraries(vmc_tick PUBLIC tvm_controller)
set_property(TARGET vmc_tick PROPERTY C_STANDARD 99)
target_compile_options(vmc_tick PRIVATE $<$<C_COMPILER_ID:GNU,Clang,AppleClang>:-ffp-contract=off>)

add_executable(franka_vmc franka_vmc.cpp)
target_link_libraries(franka_vmc PRIVATE vmc_tick Franka::Franka)

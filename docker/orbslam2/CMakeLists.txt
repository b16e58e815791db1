# The slamperf driver (slamperf_orbslam2.cc) against a built ORB-SLAM2 source tree.
cmake_minimum_required(VERSION 3.16)
project(slamperf_orbslam2 CXX)
# C++17, as libORB_SLAM2, g2o and DBoW2 (patches/0002-cxx17.patch): Eigen's aligned types in
# ORB-SLAM2's headers must be laid out the same on both sides.
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(ORB_SLAM2_ROOT "" CACHE PATH "the ORB-SLAM2 source tree, with lib/libORB_SLAM2.so built")
find_package(OpenCV 4 REQUIRED COMPONENTS core)
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(Pangolin REQUIRED)  # System.h includes the viewer's headers, which include it
find_package(PNG REQUIRED)
add_executable(slamperf-orbslam2 slamperf_orbslam2.cc)
target_include_directories(slamperf-orbslam2 PRIVATE
    ${ORB_SLAM2_ROOT} ${ORB_SLAM2_ROOT}/include ${Pangolin_INCLUDE_DIRS})
target_link_libraries(slamperf-orbslam2 PRIVATE
    ${ORB_SLAM2_ROOT}/lib/libORB_SLAM2.so ${Pangolin_LIBRARIES} opencv_core Eigen3::Eigen PNG::PNG)
install(TARGETS slamperf-orbslam2 DESTINATION bin)

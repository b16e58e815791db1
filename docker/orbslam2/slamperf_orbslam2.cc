// slamperf-orbslam2: ORB-SLAM2 stereo on one KITTI-layout sequence, headless, for slamperf.
//
//   slamperf-orbslam2 --vocabulary FILE --settings FILE --sequence DIR --out DIR [--pace]
//
// Replaces ORB-SLAM2's Examples/Stereo/stereo_kitti, which turns the viewer on in code (a
// display is needed), always sleeps to pace itself to times.txt, and leaves only
// CameraTrajectory.txt, whose KITTI saver writes a pose for lost frames too (the pose of the
// last frame before, or a motion-model guess), so a lost frame cannot be told from the file.
// This driver runs without the viewer, feeds frames as fast as ORB-SLAM2 takes them unless
// --pace (then no faster than times.txt, as stereo_kitti), and writes into DIR:
//
//   states.csv                frame,timestamp,state: System::GetTrackingState() after each
//                             frame (NO_IMAGES_YET, NOT_INITIALIZED, OK, LOST)
//   CameraTrajectory_TUM.txt  System::SaveTrajectoryTUM: "t tx ty tz qx qy qz qw" (camera 0 in
//                             the frame of the map's first keyframe) for every frame since the
//                             last map reset that was not lost
//   CameraTrajectory.txt      System::SaveTrajectoryKITTI, what stereo_kitti writes (kept for
//                             reference: it includes lost frames)
//   timing.json               {"frames": N, "seconds": S}: time spent in TrackStereo
//
// Both trajectory files are empty when no map exists at the end (a reset after which the
// system never initialised again): ORB-SLAM2's savers dereference the first keyframe.
// Images are read with libpng (8-bit grayscale; colour is converted), so the image needs no
// OpenCV image codecs. ORB-SLAM2's own messages go to stdout, this driver's to stdout too, its
// errors to stderr. Exit status: 0 done, 2 bad arguments or input, 1 a file could not be written.

#include <png.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <map>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <opencv2/core/core.hpp>

#include "System.h"

namespace {

[[noreturn]] void fail(const std::string &message, int code = 2) {
    std::cerr << "slamperf-orbslam2: error: " << message << std::endl;
    std::exit(code);
}

struct Args {
    std::string vocabulary, settings, sequence, out;
    bool pace = false;
};

const char *const kUsage =
    "usage: slamperf-orbslam2 --vocabulary FILE --settings FILE --sequence DIR --out DIR "
    "[--pace]";

Args parse_args(int argc, char **argv) {
    Args args;
    std::map<std::string, std::string *> value_flags = {{"--vocabulary", &args.vocabulary},
                                                        {"--settings", &args.settings},
                                                        {"--sequence", &args.sequence},
                                                        {"--out", &args.out}};
    for (int i = 1; i < argc; ++i) {
        const std::string flag = argv[i];
        if (flag == "--pace") {
            args.pace = true;
        } else if (flag == "--help" || flag == "-h") {
            std::cout << kUsage << std::endl;
            std::exit(0);
        } else if (value_flags.count(flag) && i + 1 < argc) {
            *value_flags[flag] = argv[++i];
        } else {
            fail("unexpected argument '" + flag + "'; " + kUsage);
        }
    }
    for (const auto &[flag, value] : value_flags)
        if (value->empty()) fail(std::string("missing ") + flag + "; " + kUsage);
    return args;
}

// times.txt: one timestamp (seconds) per line.
std::vector<double> read_times(const std::string &path) {
    std::ifstream in(path);
    if (!in) fail(path + ": cannot open (expected one timestamp per frame)");
    std::vector<double> times;
    std::string line;
    for (int n = 1; std::getline(in, line); ++n) {
        std::istringstream fields(line);
        double t;
        if (!(fields >> t) || !std::isfinite(t))
            fail(path + ":" + std::to_string(n) + ": '" + line + "' is not a timestamp");
        times.push_back(t);
    }
    if (times.empty()) fail(path + ": no timestamps");
    return times;
}

// An 8-bit grayscale image; libpng converts colour or 16-bit PNGs.
cv::Mat load_gray(const std::string &path) {
    png_image image{};
    image.version = PNG_IMAGE_VERSION;
    if (!png_image_begin_read_from_file(&image, path.c_str()))
        fail(path + ": cannot read as PNG (" + image.message + ")");
    image.format = PNG_FORMAT_GRAY;
    cv::Mat gray(static_cast<int>(image.height), static_cast<int>(image.width), CV_8UC1);
    if (!png_image_finish_read(&image, nullptr, gray.data, static_cast<png_int_32>(gray.step),
                               nullptr)) {
        const std::string message = image.message;
        png_image_free(&image);
        fail(path + ": cannot decode PNG (" + message + ")");
    }
    return gray;
}

std::string frame_path(const std::string &sequence, const char *camera, size_t i) {
    char name[32];
    std::snprintf(name, sizeof name, "/%s/%06zu.png", camera, i);
    return sequence + name;
}

const char *state_name(int state) {
    switch (state) {
        case ORB_SLAM2::Tracking::SYSTEM_NOT_READY: return "SYSTEM_NOT_READY";
        case ORB_SLAM2::Tracking::NO_IMAGES_YET: return "NO_IMAGES_YET";
        case ORB_SLAM2::Tracking::NOT_INITIALIZED: return "NOT_INITIALIZED";
        case ORB_SLAM2::Tracking::OK: return "OK";
        case ORB_SLAM2::Tracking::LOST: return "LOST";
        default: return "UNKNOWN";
    }
}

void write_file(const std::string &path, const std::string &text) {
    std::ofstream out(path);
    out << text;
    if (!out.flush()) fail(path + ": cannot write", 1);
}

}  // namespace

int main(int argc, char **argv) {
    const Args args = parse_args(argc, argv);
    const std::vector<double> times = read_times(args.sequence + "/times.txt");
    const size_t n = times.size();
    std::ofstream states(args.out + "/states.csv");
    states << "frame,timestamp,state\n" << std::setprecision(17);
    if (!states) fail(args.out + "/states.csv: cannot write", 1);

    std::cout << "slamperf-orbslam2: " << n << " stereo frames from " << args.sequence
              << (args.pace ? ", paced to times.txt" : ", unpaced") << std::endl;
    ORB_SLAM2::System slam(args.vocabulary, args.settings, ORB_SLAM2::System::STEREO, false);

    using clock = std::chrono::steady_clock;
    double busy = 0.0;
    int last = ORB_SLAM2::Tracking::SYSTEM_NOT_READY;
    std::map<int, size_t> counts;
    cv::Size size;
    for (size_t i = 0; i < n; ++i) {
        const std::string left_path = frame_path(args.sequence, "image_0", i);
        const std::string right_path = frame_path(args.sequence, "image_1", i);
        const cv::Mat left = load_gray(left_path), right = load_gray(right_path);
        if (i == 0) size = left.size();
        if (left.size() != size || right.size() != size)
            fail(right_path + ": stereo pair of " + std::to_string(left.cols) + "x" +
                 std::to_string(left.rows) + " and " + std::to_string(right.cols) + "x" +
                 std::to_string(right.rows) + "; every image must be " +
                 std::to_string(size.width) + "x" + std::to_string(size.height));
        const auto start = clock::now();
        slam.TrackStereo(left, right, times[i]);
        const double took = std::chrono::duration<double>(clock::now() - start).count();
        busy += took;
        const int state = slam.GetTrackingState();
        ++counts[state];
        states << i << ',' << times[i] << ',' << state_name(state) << '\n';
        if (state != last)
            std::cout << "slamperf-orbslam2: frame " << i << ": " << state_name(last) << " -> "
                      << state_name(state) << std::endl;
        last = state;
        if (args.pace && i + 1 < n) {
            const double wait = times[i + 1] - times[i] - took;
            if (wait > 0) std::this_thread::sleep_for(std::chrono::duration<double>(wait));
        }
    }
    if (!states.flush()) fail(args.out + "/states.csv: cannot write", 1);

    // Waits for local mapping and loop closing (and a running global BA) to finish, so the
    // saved poses are the final ones.
    slam.Shutdown();
    const std::string tum = args.out + "/CameraTrajectory_TUM.txt";
    const std::string kitti = args.out + "/CameraTrajectory.txt";
    if (last == ORB_SLAM2::Tracking::OK || last == ORB_SLAM2::Tracking::LOST) {
        slam.SaveTrajectoryTUM(tum);
        slam.SaveTrajectoryKITTI(kitti);
    } else {
        std::cout << "slamperf-orbslam2: no map at the end (state " << state_name(last)
                  << "): empty trajectories" << std::endl;
        write_file(tum, "");
        write_file(kitti, "");
    }
    std::ostringstream timing;
    timing << "{\"frames\": " << n << ", \"seconds\": " << std::setprecision(9) << busy << "}\n";
    write_file(args.out + "/timing.json", timing.str());
    std::cout << "slamperf-orbslam2: " << n << " frames in " << std::fixed << std::setprecision(2)
              << busy << " s of TrackStereo (" << (busy > 0 ? n / busy : 0.0)
              << " frames/s); states:";
    for (const auto &[state, count] : counts) std::cout << ' ' << state_name(state) << '=' << count;
    std::cout << std::endl;
    return 0;
}

// Times openFABMAP's FAB-MAP 2.0 online loop: localize(frame, matches, addQuery = true) per
// frame, as fabplace's compare_sequence does (compare with every earlier frame, then add).
// Built and run by benchmarks/openfabmap_baseline.py against a checkout of openFABMAP
// (https://github.com/arrenglover/openfabmap, BSD) that the user provides; no openFABMAP code
// is kept here. Inputs are openFABMAP's own YAML nodes, written by fabplace.openfabmap_io.
//
//   harness TREE.yml TRAIN.yml TEST.yml PZGE PZGNE [REPEATS] [SAMPLED 1|0] [DUMP.txt]
//
// Prints {"frames", "training", "per_frame_ms": [one mean per repeat]}; DUMP gets, for the
// first repeat, one line per frame: best image index, its probability, the new place's.
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>
#include <opencv2/core/core.hpp>
#include "fabmap.hpp"

static cv::Mat read_node(const std::string& path, const std::string& node) {
    cv::FileStorage fs(path, cv::FileStorage::READ);
    if (!fs.isOpened()) { std::fprintf(stderr, "cannot open %s\n", path.c_str()); std::exit(2); }
    cv::Mat m;
    fs[node] >> m;
    if (m.empty()) { std::fprintf(stderr, "%s: no node %s\n", path.c_str(), node.c_str()); std::exit(2); }
    return m;
}

int main(int argc, char** argv) {
    if (argc < 6) {
        std::fprintf(stderr, "usage: harness TREE.yml TRAIN.yml TEST.yml PZGE PZGNE [REPEATS] [SAMPLED 1|0]\n");
        return 2;
    }
    cv::Mat tree = read_node(argv[1], "ChowLiuTree");
    cv::Mat train = read_node(argv[2], "BOWImageDescs");
    cv::Mat test = read_node(argv[3], "BOWImageDescs");
    double pzge = std::atof(argv[4]), pzgne = std::atof(argv[5]);
    int repeats = argc > 6 ? std::atoi(argv[6]) : 3;
    bool sampled = argc > 7 ? std::atoi(argv[7]) != 0 : true;
    FILE* dump = argc > 8 ? std::fopen(argv[8], "w") : nullptr;  // per frame: best image, its probability, new place's
    int flags = of2::FabMap::CHOW_LIU | (sampled ? of2::FabMap::SAMPLED : of2::FabMap::MEAN_FIELD);
    std::printf("{\"frames\": %d, \"training\": %d, \"per_frame_ms\": [", test.rows, train.rows);
    for (int r = 0; r < repeats; ++r) {
        of2::FabMap2 fm(tree, pzge, pzgne, flags);
        if (sampled) fm.addTraining(train);
        std::vector<of2::IMatch> matches;
        double total = 0.0;
        for (int i = 0; i < test.rows; ++i) {
            matches.clear();  // localize appends to the vector it is given
            auto t0 = std::chrono::steady_clock::now();
            fm.localize(test.row(i), matches, true);
            total += std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
            if (dump && r == 0) {
                int best = -1; double pb = -1.0, pnew = 0.0;
                for (const auto& m : matches) {
                    if (m.imgIdx < 0) pnew = m.match;
                    else if (m.match > pb) { pb = m.match; best = m.imgIdx; }
                }
                std::fprintf(dump, "%d %.17g %.17g\n", best, pb, pnew);
            }
        }
        std::printf("%s%.6f", r ? ", " : "", total / test.rows);
    }
    std::printf("]}\n");
    if (dump) std::fclose(dump);
    return 0;
}

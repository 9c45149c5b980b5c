// A reference floor for `pointsieve denoise --method sor` (issue 15): the same
// statistical outlier removal done the plainest fast way, with nanoflann.
//
//   read an uncompressed LAS file (versions 1.0-1.4, point formats 0-10; only X, Y, Z
//   and the withheld flag are used) -> sort the points in Morton order -> build one
//   k-d tree -> k+1 nearest neighbours of every point, in Morton order, on all cores
//   (OpenMP) -> mean distance to the k neighbours other than the point itself ->
//   T = mean + c * sigma (population sigma) -> count the points whose mean > T.
//
// Like pointsieve's default, withheld points take no part. Nothing is written: the
// program prints its timings (read, sort, build, query, stats, total) and the number of
// removed points. Build with benches/build_nanoflann.sh.
//
// Usage: nanoflann_sor FILE.las [k=16] [sigma=2] [leaf=16]

#include <nanoflann.hpp>
#include <omp.h>
#include <parallel/algorithm>

#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <vector>

namespace {

using Clock = std::chrono::steady_clock;
double secs(Clock::time_point a, Clock::time_point b) {
    return std::chrono::duration<double>(b - a).count();
}

[[noreturn]] void die(const char* msg) {
    std::fprintf(stderr, "nanoflann_sor: %s\n", msg);
    std::exit(2);
}

template <class T> T get(const unsigned char* p) {
    T v;
    std::memcpy(&v, p, sizeof v);  // little-endian host assumed (x86-64)
    return v;
}

struct Cloud {
    std::vector<double> xyz;  // interleaved, Morton order
    size_t kdtree_get_point_count() const { return xyz.size() / 3; }
    double kdtree_get_pt(size_t i, size_t d) const { return xyz[3 * i + d]; }
    template <class B> bool kdtree_get_bbox(B&) const { return false; }
};

// Interleaves the low 21 bits of three integers (Z-order).
uint64_t spread21(uint64_t x) {
    x &= 0x1fffff;
    x = (x | (x << 32)) & 0x1f00000000ffffULL;
    x = (x | (x << 16)) & 0x1f0000ff0000ffULL;
    x = (x | (x << 8)) & 0x100f00f00f00f00fULL;
    x = (x | (x << 4)) & 0x10c30c30c30c30c3ULL;
    return (x | (x << 2)) & 0x1249249249249249ULL;
}

}  // namespace

int main(int argc, char** argv) {
    if (argc < 2) die("usage: nanoflann_sor FILE.las [k=16] [sigma=2] [leaf=16]");
    const size_t k = argc > 2 ? std::strtoul(argv[2], nullptr, 10) : 16;
    const double sigma = argc > 3 ? std::strtod(argv[3], nullptr) : 2.0;
    const size_t leaf = argc > 4 ? std::strtoul(argv[4], nullptr, 10) : 16;
    if (k < 1) die("k must be >= 1");

    const auto t0 = Clock::now();
    // ---- read -------------------------------------------------------------------
    FILE* f = std::fopen(argv[1], "rb");
    if (!f) die("cannot open input");
    std::fseek(f, 0, SEEK_END);
    const long size = std::ftell(f);
    std::fseek(f, 0, SEEK_SET);
    if (size < 227) die("not a LAS file (too short)");
    std::vector<unsigned char> buf(size);
    if (std::fread(buf.data(), 1, size, f) != size_t(size)) die("short read");
    std::fclose(f);
    const unsigned char* h = buf.data();
    if (std::memcmp(h, "LASF", 4) != 0) die("not a LAS file (no LASF signature)");
    const int minor = h[25];
    const uint32_t data_at = get<uint32_t>(h + 96);
    const uint8_t fmt_byte = h[104];
    if (fmt_byte & 0xC0) die("compressed (LAZ) point data is not supported");
    const int fmt = fmt_byte & 0x3f;
    if (fmt > 10) die("unknown point format");
    const size_t rec = get<uint16_t>(h + 105);
    uint64_t n = get<uint32_t>(h + 107);
    if (minor >= 4 && n == 0 && size >= 255) n = get<uint64_t>(h + 247);
    double scale[3], offset[3];
    for (int a = 0; a < 3; a++) {
        scale[a] = get<double>(h + 131 + 8 * a);
        offset[a] = get<double>(h + 155 + 8 * a);
    }
    if (rec < (fmt >= 6 ? 30u : 20u)) die("record length too short for the format");
    if (data_at + n * rec > uint64_t(size)) die("point data runs past the end of the file");
    // Withheld: bit 7 of the classification byte (formats 0-5), bit 2 of the
    // classification-flags byte (formats 6-10); both at record byte 15.
    const unsigned char withheld_mask = fmt >= 6 ? 0x04 : 0x80;
    const unsigned char* recs = h + data_at;
    std::vector<double> raw(3 * n);
    std::vector<unsigned char> keep(n);
#pragma omp parallel for schedule(static)
    for (int64_t i = 0; i < int64_t(n); i++) {
        const unsigned char* r = recs + i * rec;
        for (int a = 0; a < 3; a++)
            raw[3 * i + a] = double(get<int32_t>(r + 4 * a)) * scale[a] + offset[a];
        keep[i] = !(r[15] & withheld_mask);
    }
    buf.clear();
    buf.shrink_to_fit();
    const auto t1 = Clock::now();

    // ---- Morton order of the points taking part -----------------------------------
    double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    size_t m = 0;
    for (uint64_t i = 0; i < n; i++) {
        if (!keep[i]) continue;
        m++;
        for (int a = 0; a < 3; a++) {
            lo[a] = std::fmin(lo[a], raw[3 * i + a]);
            hi[a] = std::fmax(hi[a], raw[3 * i + a]);
        }
    }
    if (m < k + 1) die("fewer than k + 1 points");
    double qs[3];
    for (int a = 0; a < 3; a++) qs[a] = hi[a] > lo[a] ? 2097151.0 / (hi[a] - lo[a]) : 0.0;
    std::vector<std::pair<uint64_t, uint32_t>> order;
    order.reserve(m);
    for (uint64_t i = 0; i < n; i++) {
        if (!keep[i]) continue;
        uint64_t c = 0;
        for (int a = 0; a < 3; a++)
            c |= spread21(uint64_t((raw[3 * i + a] - lo[a]) * qs[a])) << a;
        order.emplace_back(c, uint32_t(i));
    }
    __gnu_parallel::sort(order.begin(), order.end());
    Cloud cloud;
    cloud.xyz.resize(3 * m);
    for (size_t j = 0; j < m; j++)
        for (int a = 0; a < 3; a++) cloud.xyz[3 * j + a] = raw[3 * order[j].second + a];
    raw.clear();
    raw.shrink_to_fit();
    order.clear();
    order.shrink_to_fit();
    const auto t2 = Clock::now();

    // ---- build --------------------------------------------------------------------
    using Tree = nanoflann::KDTreeSingleIndexAdaptor<
        nanoflann::L2_Simple_Adaptor<double, Cloud>, Cloud, 3, uint32_t>;
    Tree tree(3, cloud, nanoflann::KDTreeSingleIndexAdaptorParams(leaf));  // builds
    const auto t3 = Clock::now();

    // ---- k+1 nearest of every point, mean over the k others -------------------------
    std::vector<double> mean(m);
#pragma omp parallel
    {
        std::vector<uint32_t> idx(k + 1);
        std::vector<double> d2(k + 1);
        const nanoflann::SearchParams sp(32, 0.0f, false);  // results sorted by distance
#pragma omp for schedule(dynamic, 4096)
        for (int64_t j = 0; j < int64_t(m); j++) {
            nanoflann::KNNResultSet<double, uint32_t> rs(k + 1);
            rs.init(idx.data(), d2.data());
            tree.findNeighbors(rs, &cloud.xyz[3 * j], sp);
            // The first result is at distance 0 (the point itself or a duplicate of
            // it; either way one zero is dropped), summed nearest first as pointsieve.
            double s = 0.0;
            for (size_t r = 1; r < rs.size(); r++) s += std::sqrt(d2[r]);
            mean[j] = s / double(rs.size() - 1);
        }
    }
    const auto t4 = Clock::now();

    // ---- threshold ------------------------------------------------------------------
    long double s1 = 0.0L;
#pragma omp parallel for reduction(+ : s1)
    for (int64_t j = 0; j < int64_t(m); j++) s1 += mean[j];
    const double mu = double(s1 / m);
    long double s2 = 0.0L;
#pragma omp parallel for reduction(+ : s2)
    for (int64_t j = 0; j < int64_t(m); j++) s2 += (mean[j] - mu) * (mean[j] - mu);
    const double sd = std::sqrt(double(s2 / m));  // population sigma
    const double t = mu + sigma * sd;
    size_t removed = 0;
#pragma omp parallel for reduction(+ : removed)
    for (int64_t j = 0; j < int64_t(m); j++) removed += mean[j] > t;
    const auto t5 = Clock::now();

    std::printf(
        "nanoflann_sor points %zu (of %llu) k %zu sigma %g leaf %zu threads %d: "
        "read %.3fs sort %.3fs build %.3fs query %.3fs stats %.3fs total %.3fs "
        "mean %.9g sd %.9g threshold %.9g removed %zu\n",
        m, (unsigned long long)n, k, sigma, leaf, omp_get_max_threads(), secs(t0, t1),
        secs(t1, t2), secs(t2, t3), secs(t3, t4), secs(t4, t5), secs(t0, t5), mu, sd, t,
        removed);
    return 0;
}

// Compiled CPU soft rasteriser: the maths of deformable/rasterizer.py (see its module docstring), tiled.
//
// Plain C ABI over raw pointers (loaded with ctypes by deformable/rasterizer_compiled.py), so that building it
// needs no torch headers. Every entry point exists for float and double (suffix _f32 / _f64).
//
// Layout of a call:
//   sr_forward  one parallel region: per batch element b (one thread each) the faces' edge frames and pixel
//               boxes grown by the cull radius, binned into screen tiles; then per (b, tile): stage 1 walks
//               each face's box inside the tile N pixels at a time (8 float / 4 double lanes, in raster order
//               over the box) and compress-stores the kept pairs; stage 2 runs the transcendental parts over
//               all of the tile's kept pairs in one long loop (full lanes, independent iterations) and
//               accumulates into per-pixel buffers of the tile, which stay in L1.
//               Returns a context (face data and tile lists) for backward.
//   sr_backward recomputes the pairs tile by tile, computes dL/dx (and colour terms) tile-wide, then reduces
//               each face's pairs onto its vertices; texel gradients are scattered. Each b is owned by one thread
//               when B >= threads; otherwise per-thread gradient buffers are summed in thread order.
//   sr_free     releases the context.
//
// Vectors are GCC vector extensions of 32 bytes (AVX when the host has it); transcendental functions are
// written out below so that every lane is computed the same way and without calls.
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>
#include <algorithm>
#include <type_traits>
#ifdef _OPENMP
#include <omp.h>
#endif
#if defined(__AVX__)
#include <immintrin.h>
#endif

#define SR_ABI_VERSION 4

namespace {

typedef float vf __attribute__((vector_size(32)));
typedef int32_t vi __attribute__((vector_size(32)));
typedef double vd __attribute__((vector_size(32)));
typedef int64_t vl __attribute__((vector_size(32)));
typedef int32_t vi4 __attribute__((vector_size(16)));

template <class T> struct VT;
template <> struct VT<float> {
    typedef vf V;
    typedef vi M;
    typedef int32_t I;
    typedef vi PI;  // pixel indices
    static constexpr int N = 8;
};
template <> struct VT<double> {
    typedef vd V;
    typedef vl M;
    typedef int64_t I;
    typedef vi4 PI;
    static constexpr int N = 4;
};

// Broadcast (not V{} + x, which turns -0.0 into +0.0).
template <class V, class S> inline V splat(S x) {
    V v;
    for (unsigned i = 0; i < sizeof(V) / sizeof(S); ++i) v[i] = x;
    return v;
}

inline vf vfloor(vf x) {
#if defined(__AVX__)
    return (vf)_mm256_floor_ps((__m256)x);
#else
    vf r;
    for (int i = 0; i < 8; ++i) r[i] = std::floor(x[i]);
    return r;
#endif
}
inline vd vfloor(vd x) {
#if defined(__AVX__)
    return (vd)_mm256_floor_pd((__m256d)x);
#else
    vd r;
    for (int i = 0; i < 4; ++i) r[i] = std::floor(x[i]);
    return r;
#endif
}

// Bit i set when lane i of the mask is true.
inline int movemask(vi m) {
#if defined(__AVX__)
    return _mm256_movemask_ps((__m256)m);
#else
    int r = 0;
    for (int i = 0; i < 8; ++i) r |= (m[i] != 0) << i;
    return r;
#endif
}
inline int movemask(vl m) {
#if defined(__AVX__)
    return _mm256_movemask_pd((__m256d)m);
#else
    int r = 0;
    for (int i = 0; i < 4; ++i) r |= (m[i] != 0) << i;
    return r;
#endif
}

template <class V> inline V vmin(V a, V b) { return a < b ? a : b; }
template <class V> inline V vmax(V a, V b) { return a > b ? a : b; }

// ---- exp / expm1 / log1p: range reduction to |r| <= ln2 / 2 and Taylor polynomials long enough for the type.
template <class T> struct ExpConst;
template <> struct ExpConst<float> {
    static constexpr float lo = -87.0f, hi = 88.0f, ln2_hi = 0.693359375f, ln2_lo = -2.12194440e-4f;
    static constexpr int degree = 7;
    static constexpr int mant = 23;
    static constexpr int32_t bias = 127;
    static constexpr float magic = 12582912.0f;  // 1.5 * 2^23: adding it leaves n in the low mantissa bits
};
template <> struct ExpConst<double> {
    static constexpr double lo = -708.0, hi = 709.0, ln2_hi = 6.93147180369123816490e-01,
                            ln2_lo = 1.90821492927058770002e-10;
    static constexpr int degree = 13;
    static constexpr int mant = 52;
    static constexpr int64_t bias = 1023;
    static constexpr double magic = 6755399441055744.0;  // 1.5 * 2^52
};

// e^x = 2^n (1 + pm1), pm1 = e^r - 1 (returned separately so that expm1 keeps its relative precision).
template <class T>
inline void exp_parts(typename VT<T>::V x, typename VT<T>::V& scale, typename VT<T>::V& pm1) {
    typedef typename VT<T>::V V;
    typedef typename VT<T>::M M;
    typedef ExpConst<T> C;
    x = vmin(vmax(x, splat<V>(C::lo)), splat<V>(C::hi));
    V n = vfloor(x * (T)1.4426950408889634 + (T)0.5);
    V r = x - n * C::ln2_hi;
    r = r - n * C::ln2_lo;
    // Taylor of e^r - 1 = sum_n r^n / n!; for float in Estrin's form, whose dependency chain is half as long.
    if (sizeof(T) == 4) {
        const T c2 = (T)(1.0 / 2), c3 = (T)(1.0 / 6), c4 = (T)(1.0 / 24), c5 = (T)(1.0 / 120), c6 = (T)(1.0 / 720),
                c7 = (T)(1.0 / 5040);
        V r2 = r * r;
        V lo = (T)1 + c2 * r + (c3 + c4 * r) * r2;
        V hi = c5 + c6 * r + c7 * r2;
        pm1 = r * (lo + hi * (r2 * r2));
    } else {
        V p = splat<V>((T)1);
        for (int k = C::degree; k >= 2; --k) p = (T)1 + p * r * (T)(1.0 / k);
        pm1 = p * r;
    }
    M ni = (M)(n + C::magic) - (M)(splat<V>(C::magic));
    scale = (V)((ni + (typename VT<T>::I)C::bias) << C::mant);
}

template <class T> inline typename VT<T>::V vexp(typename VT<T>::V x) {
    typename VT<T>::V s, p;
    exp_parts<T>(x, s, p);
    return s + s * p;
}

template <class T> inline typename VT<T>::V vexpm1(typename VT<T>::V x) {
    typename VT<T>::V s, p;
    exp_parts<T>(x, s, p);
    return s * p + (s - (T)1);
}

// log1p(y) for y in [0, 1]: 2 atanh(f) with f = y / (2 + y), or ln2 + 2 atanh((y - 1) / (y + 3)) above sqrt2 - 1,
// so that |f| <= 0.1716.
template <class T> inline typename VT<T>::V vlog1p01(typename VT<T>::V y) {
    typedef typename VT<T>::V V;
    typedef typename VT<T>::M M;
    M big = y > (T)0.41421356237309503;
    V num = big ? y - (T)1 : y;
    V den = big ? y + (T)3 : y + (T)2;
    V f = num / den;
    V f2 = f * f;
    V s;
    if (sizeof(T) == 4) {  // odd powers up to f^9, Estrin's form
        V f4 = f2 * f2;
        s = ((T)1 + f2 * (T)(1.0 / 3)) + f4 * (((T)(1.0 / 5) + f2 * (T)(1.0 / 7)) + f4 * (T)(1.0 / 9));
    } else {  // up to f^21
        const int terms = 10;
        s = splat<V>((T)(1.0 / (2 * terms + 1)));
        for (int k = terms - 1; k >= 0; --k) s = (T)(1.0 / (2 * k + 1)) + f2 * s;
    }
    V base = big ? splat<V>((T)0.6931471805599453) : splat<V>((T)0);
    return base + (T)2 * f * s;
}

// softplus(x) = max(x, 0) + log1p(e^-|x|) and sigmoid(x), sharing e^-|x|.
template <class T>
inline void softplus_sigmoid(typename VT<T>::V x, typename VT<T>::V& sp, typename VT<T>::V& sig) {
    typedef typename VT<T>::V V;
    V ax = x < (T)0 ? -x : x;
    V e = vexp<T>(-ax);
    sp = vmax(x, splat<V>((T)0)) + vlog1p01<T>(e);
    V inv = (T)1 / ((T)1 + e);
    sig = x < (T)0 ? e * inv : inv;
}

template <class T> inline typename VT<T>::V vsigmoid(typename VT<T>::V x) {
    return (T)1 / ((T)1 + vexp<T>(-x));
}

template <class T> inline typename VT<T>::V vsoftplus(typename VT<T>::V x) {
    typedef typename VT<T>::V V;
    V ax = x < (T)0 ? -x : x;
    return vmax(x, splat<V>((T)0)) + vlog1p01<T>(vexp<T>(-ax));
}

// a * sign(s) (s = +-0 counts as +-1).
template <class T> inline typename VT<T>::V vmulsign(typename VT<T>::V a, typename VT<T>::V s) {
    typedef typename VT<T>::M M;
    typedef typename VT<T>::V V;
    const M sign_bit = (M)splat<V>((T)-0.0);
    return (V)((M)a ^ ((M)s & sign_bit));
}

template <class T> inline typename VT<T>::V vcopysign(typename VT<T>::V mag, typename VT<T>::V sgn) {
    typedef typename VT<T>::M M;
    typedef typename VT<T>::V V;
    const M sign_bit = (M)splat<V>((T)-0.0);
    return (V)(((M)mag & ~sign_bit) | ((M)sgn & sign_bit));
}

}  // namespace

extern "C" {

// What a call needs besides the arrays (mirrored by a ctypes.Structure in rasterizer_compiled.py).
struct SRParams {
    int32_t B, V, F, S;
    int32_t tile;       // tile side in pixels: a power of 2, at least 8
    int32_t cull_backfaces;
    int32_t T;          // texels per face edge (0: silhouette only)
    int32_t C;          // colour channels
    int32_t n_tex;      // 1 (shared texture) or B
    int32_t nthreads;
    double k;           // 1 / sqrt(sigma): coordinates are scaled by it so that squared distances are d^2 / sigma
    double theta;       // ln(1 / eps - 1): pairs with x <= -theta are culled
    double gamma;
    double radius;      // cull radius in NDC, for the boxes
};

int sr_abi_version() { return SR_ABI_VERSION; }

}  // extern "C"

namespace {

// Per (b, face): NDC vertices, edge frames and the grown pixel box.
template <class T> struct FaceData {
    T x[3], y[3], z[3];
    T ux[3], uy[3];  // unit edge directions, (1, 0) for zero-length edges
    T L[3];          // k * edge length (0 for zero-length edges)
    T invL[3];       // 1 / L[k], 0 for zero-length edges
    T bs[3];         // barycentric w_v = bs[v] * l_{v+1} (scaled signed distance to edge v+1); 0 if degenerate
    T orient;        // sign of the area (1 for zero area): orient * (-uy, ux) points inside
    T cap;           // +inf, or -1 for degenerate faces (never inside)
    int32_t r0, r1, c0, c1;  // inclusive pixel box; r0 > r1 when the face is not drawn
    int32_t degenerate, pad;
};

// Without FMA contraction: the decisions made here (zero-length edges, degenerate faces, back faces) then round
// exactly as the pure-torch path's separate multiplies and subtractions do.
template <class T>
__attribute__((optimize("fp-contract=off"))) void face_setup(const SRParams& P, const T* verts,
                                                             const int64_t* faces, int b, int f, FaceData<T>& d) {
    const T* vb = verts + (int64_t)b * P.V * 3;
    for (int v = 0; v < 3; ++v) {
        const T* p = vb + faces[f * 3 + v] * 3;
        d.x[v] = p[0];
        d.y[v] = p[1];
        d.z[v] = p[2];
    }
    // Same convention as rasterizer._edge_frames (degenerate faces, zero-length edges).
    const T tiny = std::sqrt(std::numeric_limits<T>::min());
    T ex[3], ey[3], L2[3];
    for (int k = 0; k < 3; ++k) {
        int k1 = (k + 1) % 3;
        ex[k] = d.x[k1] - d.x[k];
        ey[k] = d.y[k1] - d.y[k];
        L2[k] = ex[k] * ex[k] + ey[k] * ey[k];
    }
    T Ln[3];
    for (int k = 0; k < 3; ++k) {
        bool zero = L2[k] <= tiny;
        T L = zero ? (T)0 : std::sqrt(std::max(L2[k], tiny));
        T inv = (T)1 / std::max(L, tiny);
        d.ux[k] = zero ? (T)1 : ex[k] * inv;
        d.uy[k] = zero ? (T)0 : ey[k] * inv;
        Ln[k] = L;
        d.L[k] = (T)P.k * L;
        d.invL[k] = d.L[k] > 0 ? (T)1 / d.L[k] : (T)0;
    }
    T area2 = ey[0] * ex[2] - ex[0] * ey[2];
    T longest = std::max(std::max(L2[0], L2[1]), L2[2]);
    bool degenerate = std::fabs(area2) <= 4 * std::numeric_limits<T>::epsilon() * longest;
    d.degenerate = degenerate;
    d.orient = area2 < 0 ? (T)-1 : (T)1;
    d.cap = degenerate ? (T)-1 : std::numeric_limits<T>::infinity();
    for (int v = 0; v < 3; ++v)
        d.bs[v] = degenerate ? (T)0 : Ln[(v + 1) % 3] / ((T)P.k * std::fabs(area2));
    // Pixel box, as rasterizer._make_plan computes it (a small slack keeps it conservative under rounding).
    const int S = P.S;
    T lox = std::min(std::min(d.x[0], d.x[1]), d.x[2]), hix = std::max(std::max(d.x[0], d.x[1]), d.x[2]);
    T loy = std::min(std::min(d.y[0], d.y[1]), d.y[2]), hiy = std::max(std::max(d.y[0], d.y[1]), d.y[2]);
    const T r = (T)P.radius, half = (T)(S / 2.0), off_lo = (T)((S - 1) / 2.0 - 1e-3), off_hi = (T)((S - 1) / 2.0 + 1e-3);
    auto first = [&](T lo) { return (int)std::min(std::max(std::ceil((lo - r) * half + off_lo), (T)0), (T)S); };
    auto last = [&](T hi) { return (int)std::min(std::max(std::floor((hi + r) * half + off_hi), (T)-1), (T)(S - 1)); };
    d.c0 = first(lox);
    d.c1 = last(hix);
    d.r0 = first(loy);
    d.r1 = last(hiy);
    bool drawn = d.c1 >= d.c0 && d.r1 >= d.r0;
    if (P.cull_backfaces) {
        // x right, y down: a face whose outward normal points at the viewer has a negative cross product.
        T e1x = d.x[1] - d.x[0], e1y = d.y[1] - d.y[0], e2x = d.x[2] - d.x[0], e2y = d.y[2] - d.y[0];
        drawn = drawn && (e1x * e2y - e1y * e2x) < 0;
    }
    if (!drawn) {
        d.r0 = 1;
        d.r1 = 0;
    }
}

inline int n_tiles_side(const SRParams& P) { return (P.S + P.tile - 1) / P.tile; }

// What backward needs of a forward call, per batch element: face data, and the faces of each tile.
template <class T> struct Context {
    std::vector<std::vector<FaceData<T>>> fd;
    std::vector<std::vector<int64_t>> offsets;  // (tiles + 1) per b
    std::vector<std::vector<int32_t>> entries;
};

// Face data of batch element b and its per-tile face lists (face indices ascending, so that results do not
// depend on threads).
template <class T>
void prepare_b(const SRParams& P, const T* verts, const int64_t* faces, int b, Context<T>& cx) {
    const int nts = n_tiles_side(P), nt = nts * nts, TS = P.tile;
    std::vector<FaceData<T>>& fd = cx.fd[b];
    std::vector<int64_t>& off = cx.offsets[b];
    fd.resize(P.F);
    off.assign(nt + 1, 0);
    for (int f = 0; f < P.F; ++f) {
        FaceData<T>& d = fd[f];
        face_setup<T>(P, verts, faces, b, f, d);
        if (d.r0 > d.r1) continue;
        for (int ty = d.r0 / TS; ty <= d.r1 / TS; ++ty)
            for (int tx = d.c0 / TS; tx <= d.c1 / TS; ++tx) off[ty * nts + tx + 1]++;
    }
    for (int t = 0; t < nt; ++t) off[t + 1] += off[t];
    std::vector<int32_t>& ent = cx.entries[b];
    ent.resize(std::max<int64_t>(off[nt], 1));
    std::vector<int64_t> cur(off.begin(), off.end() - 1);
    for (int f = 0; f < P.F; ++f) {
        const FaceData<T>& d = fd[f];
        if (d.r0 > d.r1) continue;
        for (int ty = d.r0 / TS; ty <= d.r1 / TS; ++ty)
            for (int tx = d.c0 / TS; tx <= d.c1 / TS; ++tx) ent[cur[ty * nts + tx]++] = f;
    }
}

// A face in a tile's frame: the per-pair quantities are linear in the pixel's scaled offset (px, py) from the
// tile's first pixel centre: l_k = lA + lI py + lJ px (signed distance to edge k's line, positive inside) and
// s_k = sA + sI py + sJ px (position along edge k), in units of sqrt(sigma).
template <class T> struct FaceTile {
    T lA[3], lI[3], lJ[3], sA[3], sI[3], sJ[3];
    T ax[3], ay[3];  // vertices (scaled, tile-relative)
    int rr0, cc0, rows, cols, nbox;  // the face's box inside the tile (tile-local)
    T inv_cols;
};

template <class T>
inline void face_tile(const SRParams& P, const FaceData<T>& d, int ty0, int tx0, FaceTile<T>& ft) {
    const int S = P.S, TS = P.tile;
    const T ox = (T)(2 * tx0 + 1 - S) / (T)S, oy = (T)(2 * ty0 + 1 - S) / (T)S;
    for (int k = 0; k < 3; ++k) {
        const T ax = (d.x[k] - ox) * (T)P.k, ay = (d.y[k] - oy) * (T)P.k;
        const T oux = d.orient * d.ux[k], ouy = d.orient * d.uy[k];
        ft.ax[k] = ax;
        ft.ay[k] = ay;
        // l = orient (ux (py - ay) - uy (px - ax)), s = ux (px - ax) + uy (py - ay)
        ft.lA[k] = ouy * ax - oux * ay;
        ft.lI[k] = oux;
        ft.lJ[k] = -ouy;
        ft.sA[k] = -(d.ux[k] * ax + d.uy[k] * ay);
        ft.sI[k] = d.uy[k];
        ft.sJ[k] = d.ux[k];
    }
    ft.rr0 = std::max(d.r0, ty0) - ty0;
    ft.cc0 = std::max(d.c0, tx0) - tx0;
    ft.rows = std::min(d.r1, ty0 + TS - 1) - ty0 - ft.rr0 + 1;
    ft.cols = std::min(d.c1, tx0 + TS - 1) - tx0 - ft.cc0 + 1;
    ft.nbox = ft.rows * ft.cols;
    ft.inv_cols = (T)1 / (T)ft.cols;
}

// Coverage terms of a vector of pairs at scaled offsets (px, py).
template <class T> struct Pair {
    typedef typename VT<T>::V V;
    V l[3], tcl[3], d2[3], u, m, x;
};

template <class T>
inline void coverage(const FaceData<T>& d, const FaceTile<T>& ft, typename VT<T>::V px, typename VT<T>::V py,
                     Pair<T>& q) {
    typedef typename VT<T>::V V;
    for (int k = 0; k < 3; ++k) {
        q.l[k] = ft.lA[k] + ft.lI[k] * py + ft.lJ[k] * px;
        V s = ft.sA[k] + ft.sI[k] * py + ft.sJ[k] * px;
        q.tcl[k] = vmin(vmax(s, splat<V>((T)0)), splat<V>(d.L[k]));
        V r = s - q.tcl[k];
        q.d2[k] = q.l[k] * q.l[k] + r * r;
    }
    q.u = vmin(vmin(q.d2[0], q.d2[1]), q.d2[2]);
    q.m = vmin(vmin(vmin(q.l[0], q.l[1]), q.l[2]), splat<V>(d.cap));
    q.x = vcopysign<T>(q.u, q.m);
}

// Clipped, renormalised barycentrics wt, the raw ones w, their clipped sum, and the depth.
template <class T> struct Bary {
    typedef typename VT<T>::V V;
    V w[3], wt[3], ssum, z;
};

template <class T> inline void barycentrics(const FaceData<T>& d, const Pair<T>& q, Bary<T>& br) {
    typedef typename VT<T>::V V;
    if (d.degenerate) {
        for (int v = 0; v < 3; ++v) br.w[v] = br.wt[v] = splat<V>((T)(1.0 / 3.0));
        br.ssum = splat<V>((T)1);
    } else {
        V c[3];
        for (int v = 0; v < 3; ++v) {
            br.w[v] = q.l[(v + 1) % 3] * d.bs[v];
            c[v] = vmin(vmax(br.w[v], splat<V>((T)0)), splat<V>((T)1));
        }
        br.ssum = c[0] + c[1] + c[2];
        V inv = (T)1 / br.ssum;
        for (int v = 0; v < 3; ++v) br.wt[v] = c[v] * inv;
    }
    br.z = br.wt[0] * d.z[0] + br.wt[1] * d.z[1] + br.wt[2] * d.z[2];
}

// rasterizer._texel (clipped barycentrics w1, w2): texel indices, as values of T.
template <class T> inline typename VT<T>::V vtexel(typename VT<T>::V w1, typename VT<T>::V w2, int Tn) {
    typedef typename VT<T>::V V;
    typedef typename VT<T>::M M;
    const V zero = splat<V>((T)0), top = splat<V>((T)(Tn - 1));
    V f = w1 * (T)Tn, t = w2 * (T)Tn;
    V a = vmin(vmax(vfloor(f), zero), top);
    V b = vmin(vmax(vfloor(t), zero), top);
    V sum = f + t;
    a -= vmax(a + b - top, zero);
    M upper = ((sum - a) - b > (T)1) & (a + b < top);
    V i = upper ? top - a : a, j = upper ? top - b : b;
    return i * (T)Tn + j;
}

// Softmax exponents at or below this give weight exactly 0 (rasterizer._EXP_CUTOFF).
constexpr double EXP_CUTOFF = -30.0;
constexpr double RGB_TINY = 1e-10;

// Lane-index tables for compress-storing the kept lanes of a mask: row m lists the set bits of m (then 0s),
// as 32-bit indices (for pixel indices and floats) and as lane indices of T's width (for doubles).
template <class T> struct CompressLUT {
    static constexpr int N = VT<T>::N;
    typedef typename VT<T>::M M;
    typedef typename VT<T>::PI PI;
    PI idx32[1 << N];
    M idxT[1 << N];
    CompressLUT() {
        for (int m = 0; m < (1 << N); ++m) {
            int n = 0;
            for (int i = 0; i < N; ++i) idx32[m][i] = idxT[m][i] = 0;
            for (int i = 0; i < N; ++i)
                if ((m >> i) & 1) {
                    idx32[m][n] = i;
                    idxT[m][n] = i;
                    ++n;
                }
        }
    }
};
template <class T> const CompressLUT<T>& compress_lut() {
    static const CompressLUT<T> lut;
    return lut;
}

template <class T> inline void storeu(T* p, typename VT<T>::V v) { std::memcpy(p, &v, sizeof(v)); }
template <class T> inline typename VT<T>::V loadu(const T* p) {
    typename VT<T>::V v;
    std::memcpy(&v, p, sizeof(v));
    return v;
}
template <class T> inline void storeu_pi(int32_t* p, typename VT<T>::PI v) { std::memcpy(p, &v, sizeof(v)); }
template <class T> inline typename VT<T>::PI loadu_pi(const int32_t* p) {
    typename VT<T>::PI v;
    std::memcpy(&v, p, sizeof(v));
    return v;
}

template <class T> struct TileBuffers {
    typedef typename VT<T>::V V;
    // Per-pixel accumulators of the tile, indexed r * TS + c; one extra vector at the end takes the writes of
    // padding lanes (pixel `TS * TS`).
    std::vector<V> logt, zmin, den, num, gl, o, qc;
    // The kept pairs of the tile, face after face (structure of arrays): x = delta d^2 / sigma, the tile-local
    // pixel r * TS + c, and when textured the depth, the clipped barycentrics w1, w2 and the face's entry.
    std::vector<T> x, z, w1, w2, a, b, c;
    std::vector<int32_t> pix, ent, sel;
    std::vector<int32_t> start;  // first pair of each face (entry) of the tile; one more at the end
    int64_t cap = 0;
    void reserve(int64_t n, bool tex) {
        if (n <= cap) return;
        cap = std::max<int64_t>(n, 2 * cap);
        for (auto* v : {&x, &a, &b}) v->resize(cap);
        pix.resize(cap);
        sel.resize(cap);
        if (tex) {
            for (auto* v : {&z, &w1, &w2, &c}) v->resize(cap);
            ent.resize(cap);
        }
    }
};

template <class T> inline T* sc(std::vector<typename VT<T>::V>& v) { return reinterpret_cast<T*>(v.data()); }

template <class T> inline int64_t tex_base(const SRParams& P, int b, int f) {
    int tb = P.n_tex == 1 ? 0 : b;
    return ((int64_t)tb * P.F + f) * (int64_t)(P.T * P.T) * P.C;
}

// Stage 1: the pairs of a face's box inside the tile, N pixels at a time in raster order over the box (so that
// lanes are not wasted on narrow boxes), compress-storing the kept ones at `at` of the tile's pair arrays.
// Branch-free, so that consecutive vectors overlap. Returns the number kept.
template <class T, bool TEX>
inline int stage1(const SRParams& P, const FaceData<T>& d, const FaceTile<T>& ft, T h, int32_t entry,
                  TileBuffers<T>& tb, int64_t at) {
    typedef typename VT<T>::V V;
    typedef typename VT<T>::M M;
    typedef typename VT<T>::PI PI;
    constexpr int N = VT<T>::N;
    const CompressLUT<T>& lut = compress_lut<T>();
    const T neg_theta = (T)-P.theta, TS = (T)P.tile;
    const T cols = (T)ft.cols, inv = ft.inv_cols, half_inv = (T)0.5 * ft.inv_cols, nbox = (T)ft.nbox;
    const T px0 = (T)ft.cc0 * h, py0 = (T)ft.rr0 * h, pix0 = (T)(ft.rr0 * P.tile + ft.cc0);
    V lane;
    for (int i = 0; i < N; ++i) lane[i] = (T)i;
    T* xo = tb.x.data() + at;
    int32_t* po = tb.pix.data() + at;
    int n = 0;
    for (int t0 = 0; t0 < ft.nbox; t0 += N) {
        V t = lane + (T)t0;
        V i = vfloor(t * inv + half_inv);  // row in the box: floor((t + 1/2) / cols), exact for these sizes
        V j = t - i * cols;
        Pair<T> q;
        coverage(d, ft, j * h + px0, i * h + py0, q);
        M kept = (q.x > neg_theta) & (t < nbox);
        const int mm = movemask(kept);
        PI pix = __builtin_convertvector(i * TS + j + pix0, PI);
        storeu<T>(xo + n, __builtin_shuffle(q.x, lut.idxT[mm]));
        storeu_pi<T>(po + n, __builtin_shuffle(pix, lut.idx32[mm]));
        if (TEX) {
            Bary<T> br;
            barycentrics(d, q, br);
            storeu<T>(tb.z.data() + at + n, __builtin_shuffle(br.z, lut.idxT[mm]));
            storeu<T>(tb.w1.data() + at + n, __builtin_shuffle(br.wt[1], lut.idxT[mm]));
            storeu<T>(tb.w2.data() + at + n, __builtin_shuffle(br.wt[2], lut.idxT[mm]));
            PI e;
            for (int l = 0; l < N; ++l) e[l] = entry;
            storeu_pi<T>(tb.ent.data() + at + n, e);
        }
        n += __builtin_popcount(mm);
    }
    return n;
}

// Stage 1 over all faces of a (b, tile); tb.start gets each face's first pair. The pair count is padded to a
// multiple of 2 N with harmless pairs on the spare pixel (the tile-wide loops take two vectors at a time). Returns the (unpadded) pair count.
// When textured, each face's texel block (and its gradient, when given) is prefetched here: the colour loops
// run after the tile's pairs are collected, and by then the (otherwise cache-missing) rows are in cache.
template <class T, bool TEX>
int64_t tile_pairs(const SRParams& P, const FaceData<T>* fd, const int32_t* entries, int64_t e0, int64_t e1, int b,
                   int ty0, int tx0, TileBuffers<T>& tb, const T* tex = nullptr, const T* gtex = nullptr) {
    constexpr int N = VT<T>::N;
    const T h = (T)(P.k * 2.0 / P.S);
    const int64_t block = (int64_t)P.T * P.T * P.C;
    tb.start.resize(e1 - e0 + 1);
    int64_t total = 0;
    for (int64_t e = e0; e < e1; ++e) {
        const FaceData<T>& d = fd[entries[e]];
        if (e + 1 < e1) __builtin_prefetch(&fd[entries[e + 1]]);
        if (TEX && tex) {
            const T* tf = tex + tex_base<T>(P, b, entries[e]);
            for (int64_t o = 0; o < block; o += 64 / sizeof(T)) __builtin_prefetch(tf + o);
            if (gtex) {
                const T* gf = gtex + tex_base<T>(P, b, entries[e]);
                for (int64_t o = 0; o < block; o += 64 / sizeof(T)) __builtin_prefetch(gf + o, 1);
            }
        }
        FaceTile<T> ft;
        face_tile(P, d, ty0, tx0, ft);
        tb.reserve(total + ft.nbox + 4 * N, TEX);
        tb.start[e - e0] = (int32_t)total;
        total += stage1<T, TEX>(P, d, ft, h, (int32_t)(e - e0), tb, total);
    }
    tb.start[e1 - e0] = (int32_t)total;
    for (int64_t k = total; k < (total + 2 * N - 1) / (2 * N) * (2 * N); ++k) {
        tb.x[k] = 0;
        tb.pix[k] = P.tile * P.tile;
        if (TEX) {
            tb.z[k] = tb.w1[k] = tb.w2[k] = 0;
            tb.ent[k] = 0;
        }
    }
    return total;
}

// ------------------------------------------------------------------------------------------------------------
// Forward
// ------------------------------------------------------------------------------------------------------------
template <class T, bool TEX>
int64_t forward_unit(const SRParams& P, const FaceData<T>* fd, const int64_t* offsets, const int32_t* entries,
                     const T* tex, int b, int tile, TileBuffers<T>& tb, T* alpha, T* logt_out, T* rgb, T* zmin_out,
                     T* den_out) {
    typedef typename VT<T>::V V;
    typedef typename VT<T>::M M;
    typedef typename VT<T>::PI PI;
    constexpr int N = VT<T>::N;
    const int TS = P.tile, NB = TS / N, S = P.S, nts = n_tiles_side(P);
    const int ty0 = (tile / nts) * TS, tx0 = (tile % nts) * TS;
    const int C = P.C;
    std::fill(tb.logt.begin(), tb.logt.end(), splat<V>((T)0));
    if (TEX) {
        std::fill(tb.zmin.begin(), tb.zmin.end(), splat<V>(std::numeric_limits<T>::infinity()));
        std::fill(tb.den.begin(), tb.den.end(), splat<V>((T)0));
        std::fill(tb.num.begin(), tb.num.end(), splat<V>((T)0));
    }
    T* logt = sc<T>(tb.logt);
    T* zmin = sc<T>(tb.zmin);
    const int64_t e0 = offsets[tile], e1 = offsets[tile + 1];
    const int64_t total = e1 > e0 ? tile_pairs<T, TEX>(P, fd, entries, e0, e1, b, ty0, tx0, tb, tex) : 0;
    // Pass 1: log(1 - A) and, when textured, the nearest kept depth (each face's pixels are distinct, so the
    // scatter within a vector never collides... and across vectors it runs in order).
    for (int64_t k = 0; k < total; k += 2 * N) {
        // Two independent vectors per iteration: the softplus chains are long, and this lets them overlap.
        V sp0 = vsoftplus<T>(loadu<T>(tb.x.data() + k)), sp1 = vsoftplus<T>(loadu<T>(tb.x.data() + k + N));
        PI pix0 = loadu_pi<T>(tb.pix.data() + k), pix1 = loadu_pi<T>(tb.pix.data() + k + N);
        for (int i = 0; i < N; ++i) logt[pix0[i]] -= sp0[i];
        for (int i = 0; i < N; ++i) logt[pix1[i]] -= sp1[i];
        if (TEX) {
            for (int half = 0; half < 2; ++half) {
                V z = loadu<T>(tb.z.data() + k + half * N);
                PI pix = half ? pix1 : pix0;
                for (int i = 0; i < N; ++i) zmin[pix[i]] = std::min(zmin[pix[i]], z[i]);
            }
        }
    }
    // Pass 2 (textured): softmax weights, then colours of the pairs whose weight is not 0.
    if (TEX && total) {
        const int Tn = P.T;
        const T inv_gamma = (T)(1.0 / P.gamma), cutoff = (T)EXP_CUTOFF;
        T* den = sc<T>(tb.den);
        T* num = sc<T>(tb.num);
        const int64_t plane = (int64_t)TS * TS + N;
        const CompressLUT<T>& lut = compress_lut<T>();
        PI lane32;
        for (int i = 0; i < N; ++i) lane32[i] = i;
        int64_t nsel = 0;
        for (int64_t k = 0; k < total; k += N) {
            V D = vsigmoid<T>(loadu<T>(tb.x.data() + k));
            PI pix = loadu_pi<T>(tb.pix.data() + k);
            V zm;
            for (int i = 0; i < N; ++i) zm[i] = zmin[pix[i]];
            V a = vmin((zm - loadu<T>(tb.z.data() + k)) * inv_gamma, splat<V>((T)0));
            M live = a > cutoff;
            V w = live ? D * vexp<T>(a) : splat<V>((T)0);
            storeu<T>(tb.a.data() + k, w);
            storeu<T>(tb.b.data() + k, vtexel<T>(loadu<T>(tb.w1.data() + k), loadu<T>(tb.w2.data() + k), Tn));
            const int mm = movemask(live);
            storeu_pi<T>(tb.sel.data() + nsel, __builtin_shuffle(lane32 + (int32_t)k, lut.idx32[mm]));
            nsel += __builtin_popcount(mm);
        }
        for (int64_t s = 0; s < nsel; ++s) {
            const int64_t k = tb.sel[s];
            if (k >= total) break;  // padding pairs come last
            const int p = tb.pix[k];
            const T w = tb.a[k];
            const T* c = tex + tex_base<T>(P, b, entries[e0 + tb.ent[k]]) + (int64_t)tb.b[k] * C;
            den[p] += w;
            for (int ch = 0; ch < C; ++ch) num[ch * plane + p] += w * c[ch];
        }
    }
    // Write out the tile.
    const int rows = std::min(TS, S - ty0), cols = std::min(TS, S - tx0);
    for (int r = 0; r < rows; ++r) {
        for (int blk = 0; blk < NB && blk * N < cols; ++blk) {
            const int idx = r * NB + blk;
            V lt = tb.logt[idx];
            V al = -vexpm1<T>(lt);
            V dn, zm;
            if (TEX) {
                dn = tb.den[idx] + (T)RGB_TINY;
                zm = tb.zmin[idx];
            }
            for (int i = 0; i < N && blk * N + i < cols; ++i) {
                const int64_t p = (int64_t)b * S * S + (int64_t)(ty0 + r) * S + tx0 + blk * N + i;
                alpha[p] = al[i];
                logt_out[p] = lt[i];
                if (TEX) {
                    den_out[p] = dn[i];
                    zmin_out[p] = zm[i];
                    for (int ch = 0; ch < C; ++ch)
                        rgb[p * C + ch] = sc<T>(tb.num)[ch * ((int64_t)TS * TS + N) + idx * N + i] / dn[i];
                }
            }
        }
    }
    return total;
}

template <class T> void init_buffers(const SRParams& P, TileBuffers<T>& tb, bool tex) {
    typedef typename VT<T>::V V;
    constexpr int N = VT<T>::N;
    const int nb = P.tile * P.tile / N + 1;  // + the spare vector for padding lanes
    tb.logt.assign(nb, V{});
    tb.gl.assign(nb, V{});
    if (tex) {
        tb.zmin.assign(nb, V{});
        tb.den.assign(nb, V{});
        tb.o.assign(nb, V{});
        tb.num.assign((size_t)nb * P.C, V{});
        tb.qc.assign((size_t)nb * P.C, V{});
    }
    tb.reserve((int64_t)P.tile * P.tile * 8, tex);
}

// The whole forward call in one parallel region (each fork / barrier costs a lot on a loaded machine): per b
// the face data and tile lists, then the (b, tile) units.
template <class T>
int64_t forward(const SRParams& P, const T* verts, const int64_t* faces, const T* tex, T* alpha, T* logt, T* rgb,
                T* zmin, T* den, Context<T>& cx) {
    const int nts = n_tiles_side(P), nt = nts * nts;
    const int64_t units = (int64_t)P.B * nt;
    const bool textured = tex != nullptr && P.T > 0;
    cx.fd.resize(P.B);
    cx.offsets.resize(P.B);
    cx.entries.resize(P.B);
    int64_t pairs = 0;
    auto unit = [&](TileBuffers<T>& tb, int b, int tile) {
        const FaceData<T>* fd = cx.fd[b].data();
        const int64_t* off = cx.offsets[b].data();
        const int32_t* ent = cx.entries[b].data();
        return textured ? forward_unit<T, true>(P, fd, off, ent, tex, b, tile, tb, alpha, logt, rgb, zmin, den)
                        : forward_unit<T, false>(P, fd, off, ent, tex, b, tile, tb, alpha, logt, rgb, zmin, den);
    };
    if (P.B >= P.nthreads) {
        // A batch element per work item, prepared and rendered by one thread: no barrier but the last.
#pragma omp parallel num_threads(P.nthreads) reduction(+ : pairs)
        {
            TileBuffers<T> tb;
            init_buffers<T>(P, tb, textured);
#pragma omp for schedule(dynamic, 1)
            for (int b = 0; b < P.B; ++b) {
                prepare_b<T>(P, verts, faces, b, cx);
                for (int tile = 0; tile < nt; ++tile) pairs += unit(tb, b, tile);
            }
        }
        return pairs;
    }
#pragma omp parallel num_threads(P.nthreads) reduction(+ : pairs)
    {
#pragma omp for schedule(dynamic, 1)
        for (int b = 0; b < P.B; ++b) prepare_b<T>(P, verts, faces, b, cx);
        TileBuffers<T> tb;
        init_buffers<T>(P, tb, textured);
#pragma omp for schedule(dynamic, 4)
        for (int64_t u = 0; u < units; ++u) pairs += unit(tb, (int)(u / nt), (int)(u % nt));
    }
    return pairs;
}

// ------------------------------------------------------------------------------------------------------------
// Backward
// ------------------------------------------------------------------------------------------------------------
template <class T> inline T hsum(typename VT<T>::V v) {
    T s = 0;
    for (int i = 0; i < VT<T>::N; ++i) s += v[i];
    return s;
}

// Gradients of one (b, tile): adds into gv (this b's (V, 3) vertex gradients) and gt (texel gradients, indexed
// like the textures; may be a per-thread buffer).
//
// Stage 1 collects the tile's kept pairs; a tile-wide pass computes each pair's dL/dx (x = delta d^2 / sigma)
// and, when textured, dL/dz and the texel gradients; then each face's pairs are reduced onto its vertices.
template <class T, bool TEX>
void backward_unit(const SRParams& P, const int64_t* faces, const FaceData<T>* fd, const int64_t* offsets,
                   const int32_t* entries, const T* tex, const T* g_alpha, const T* g_rgb, const T* logt_in,
                   const T* zmin_in, const T* den_in, const T* rgb_in, int b, int tile, TileBuffers<T>& tb, T* gv,
                   T* gt) {
    typedef typename VT<T>::V V;
    typedef typename VT<T>::M M;
    typedef typename VT<T>::PI PI;
    constexpr int N = VT<T>::N;
    const int TS = P.tile, NB = TS / N, S = P.S, nts = n_tiles_side(P), C = P.C;
    const int shift = __builtin_ctz(TS);
    const int ty0 = (tile / nts) * TS, tx0 = (tile % nts) * TS;
    const T h = (T)(P.k * 2.0 / S);
    const int64_t e0 = offsets[tile], e1 = offsets[tile + 1];
    if (e0 == e1) return;
    // Per-pixel terms: g_logt = -dL/dalpha exp(logt); q_c = dL/drgb_c / den; o = sum_c q_c rgb_c.
    const bool colour = TEX && g_rgb != nullptr;
    const int rows = std::min(TS, S - ty0), cols = std::min(TS, S - tx0);
    const int64_t plane = (int64_t)TS * TS + N;
    std::fill(tb.gl.begin(), tb.gl.end(), splat<V>((T)0));
    if (colour) {
        std::fill(tb.zmin.begin(), tb.zmin.end(), splat<V>(std::numeric_limits<T>::infinity()));
        std::fill(tb.o.begin(), tb.o.end(), splat<V>((T)0));
        std::fill(tb.qc.begin(), tb.qc.end(), splat<V>((T)0));
    }
    T* zmin = sc<T>(tb.zmin);
    T* ob = sc<T>(tb.o);
    T* qc = sc<T>(tb.qc);
    T* gl = sc<T>(tb.gl);
    for (int r = 0; r < rows; ++r) {
        for (int blk = 0; blk < NB && blk * N < cols; ++blk) {
            const int idx = r * NB + blk;
            if (g_alpha) {
                V ga = splat<V>((T)0), lt = splat<V>((T)0);
                for (int i = 0; i < N && blk * N + i < cols; ++i) {
                    const int64_t p = (int64_t)b * S * S + (int64_t)(ty0 + r) * S + tx0 + blk * N + i;
                    ga[i] = g_alpha[p];
                    lt[i] = logt_in[p];
                }
                tb.gl[idx] = -ga * vexp<T>(lt);
            }
            if (colour) {
                for (int i = 0; i < N && blk * N + i < cols; ++i) {
                    const int64_t p = (int64_t)b * S * S + (int64_t)(ty0 + r) * S + tx0 + blk * N + i;
                    const int lp = idx * N + i;
                    zmin[lp] = zmin_in[p];
                    T o = 0;
                    for (int ch = 0; ch < C; ++ch) {
                        T qv = g_rgb[p * C + ch] / den_in[p];
                        qc[ch * plane + lp] = qv;
                        o += qv * rgb_in[p * C + ch];
                    }
                    ob[lp] = o;
                }
            }
        }
    }
    const int64_t total = tile_pairs<T, TEX>(P, fd, entries, e0, e1, b, ty0, tx0, tb, colour ? tex : nullptr,
                                             colour ? gt : nullptr);
    if (!total) return;
    const V zero = splat<V>((T)0);
    // Tile-wide: dL/dx into tb.a and, with colour, dL/dz into tb.b.
    if (!colour) {
        for (int64_t k = 0; k < total; k += 2 * N) {
            V D0 = vsigmoid<T>(loadu<T>(tb.x.data() + k)), D1 = vsigmoid<T>(loadu<T>(tb.x.data() + k + N));
            PI pix0 = loadu_pi<T>(tb.pix.data() + k), pix1 = loadu_pi<T>(tb.pix.data() + k + N);
            V g0, g1;
            for (int i = 0; i < N; ++i) g0[i] = gl[pix0[i]];
            for (int i = 0; i < N; ++i) g1[i] = gl[pix1[i]];
            storeu<T>(tb.a.data() + k, -g0 * D0);  // d logt / dx = -D
            storeu<T>(tb.a.data() + k + N, -g1 * D1);
        }
    } else {
        const int Tn = P.T;
        const T inv_gamma = (T)(1.0 / P.gamma), cutoff = (T)EXP_CUTOFF;
        const CompressLUT<T>& lut = compress_lut<T>();
        PI lane32;
        for (int i = 0; i < N; ++i) lane32[i] = i;
        int64_t nsel = 0;
        // Weights w = D E; tb.c keeps E, tb.b the texel, tb.a the weight; sel lists the pairs with w != 0.
        for (int64_t k = 0; k < total; k += N) {
            V D = vsigmoid<T>(loadu<T>(tb.x.data() + k));
            PI pix = loadu_pi<T>(tb.pix.data() + k);
            V zm;
            for (int i = 0; i < N; ++i) zm[i] = zmin[pix[i]];
            V a = vmin((zm - loadu<T>(tb.z.data() + k)) * inv_gamma, zero);
            M live = a > cutoff;
            V E = live ? vexp<T>(a) : zero;
            storeu<T>(tb.c.data() + k, E);
            storeu<T>(tb.a.data() + k, D * E);
            storeu<T>(tb.b.data() + k, vtexel<T>(loadu<T>(tb.w1.data() + k), loadu<T>(tb.w2.data() + k), Tn));
            const int mm = movemask(live);
            storeu_pi<T>(tb.sel.data() + nsel, __builtin_shuffle(lane32 + (int32_t)k, lut.idx32[mm]));
            nsel += __builtin_popcount(mm);
        }
        // Colour pairs: dL/dw = sum_c q_c (col_c - rgb_c) (into tb.z, no longer needed), texel gradients w q_c.
        for (int64_t k = 0; k < total; ++k) tb.z[k] = 0;
        for (int64_t s = 0; s < nsel; ++s) {
            const int64_t k = tb.sel[s];
            if (k >= total) break;
            const int p = tb.pix[k];
            const int f = entries[e0 + tb.ent[k]];
            const int64_t t = tex_base<T>(P, b, f) + (int64_t)tb.b[k] * C;
            const T w = tb.a[k];
            T acc = -ob[p];
            for (int ch = 0; ch < C; ++ch) {
                const T qv = qc[ch * plane + p];
                acc += qv * tex[t + ch];
                gt[t + ch] += w * qv;
            }
            tb.z[k] = acc;
        }
        for (int64_t k = 0; k < total; k += N) {
            V D = vsigmoid<T>(loadu<T>(tb.x.data() + k));
            PI pix = loadu_pi<T>(tb.pix.data() + k);
            V g;
            for (int i = 0; i < N; ++i) g[i] = gl[pix[i]];
            V dw = loadu<T>(tb.z.data() + k), E = loadu<T>(tb.c.data() + k), w = loadu<T>(tb.a.data() + k);
            // dw/dx = E dD/dx = E D (1 - D); z_min is held fixed.
            storeu<T>(tb.a.data() + k, (dw * E * ((T)1 - D) - g) * D);
            storeu<T>(tb.b.data() + k, dw * w * (-inv_gamma));
        }
    }
    // Per face: the vertex gradients of its pairs.
    PI lane32;
    for (int i = 0; i < N; ++i) lane32[i] = i;
    const T k_scale = (T)P.k;
    for (int64_t e = e0; e < e1; ++e) {
        const int f = entries[e];
        const FaceData<T>& d = fd[f];
        FaceTile<T> ft;
        face_tile(P, d, ty0, tx0, ft);
        const int32_t k0 = tb.start[e - e0], k1 = tb.start[e - e0 + 1];
        V acx[3] = {}, acy[3] = {}, acz[3] = {};
        for (int32_t k = k0; k < k1; k += N) {
            PI pix = loadu_pi<T>(tb.pix.data() + k);
            M valid = __builtin_convertvector(lane32 < (k1 - k), M);
            V px = __builtin_convertvector(pix & (TS - 1), V) * h;
            V py = __builtin_convertvector(pix >> shift, V) * h;
            Pair<T> q;
            coverage(d, ft, px, py, q);
            V gx = valid ? loadu<T>(tb.a.data() + k) : zero;
            if (colour) {
                V gz = valid ? loadu<T>(tb.b.data() + k) : zero;
                Bary<T> br;
                barycentrics(d, q, br);
                for (int v2 = 0; v2 < 3; ++v2) acz[v2] += gz * br.wt[v2];
                if (!d.degenerate) {
                    // Through wt = clip(w) / ssum and the clip: dL/dw_v, then dL/dp through the raw
                    // barycentrics (grad_p w_v = bs_v n_{v+1}), and dw_v/dP_j = -w_j grad_p w_v.
                    V gs = gz / br.ssum;
                    V Gx = zero, Gy = zero;
                    for (int v2 = 0; v2 < 3; ++v2) {
                        M in = (br.w[v2] >= (T)0) & (br.w[v2] <= (T)1);
                        V gw = in ? (d.z[v2] - br.z) * gs : zero;
                        const int kk = (v2 + 1) % 3;
                        gw *= d.bs[v2];
                        Gx += gw * (-d.orient * d.uy[kk]);
                        Gy += gw * (d.orient * d.ux[kk]);
                    }
                    for (int j = 0; j < 3; ++j) {
                        acx[j] -= br.w[j] * Gx;
                        acy[j] -= br.w[j] * Gy;
                    }
                }
            }
            // x = delta d^2 / sigma with d^2 = |p - c|^2 to the closest point c = A + t e of the closest edge:
            // d(d^2)/dA = -2 (p - c)(1 - t), d(d^2)/dB = -2 (p - c) t.
            V g = vmulsign<T>(gx, q.m) * (T)-2;
            // The closest edge (first on ties: a shared closest vertex gets the same gradient from either).
            M s0 = (q.d2[0] <= q.d2[1]) & (q.d2[0] <= q.d2[2]);
            M s1 = ~s0 & (q.d2[1] <= q.d2[2]);
            M s2 = ~(s0 | s1);
            V qx[3], qy[3], tt[3];
            for (int kk = 0; kk < 3; ++kk) {
                qx[kk] = (px - ft.ax[kk]) - q.tcl[kk] * d.ux[kk];
                qy[kk] = (py - ft.ay[kk]) - q.tcl[kk] * d.uy[kk];
                tt[kk] = q.tcl[kk] * d.invL[kk];
            }
            V sx = s0 ? qx[0] : (s1 ? qx[1] : qx[2]);
            V sy = s0 ? qy[0] : (s1 ? qy[1] : qy[2]);
            V st = s0 ? tt[0] : (s1 ? tt[1] : tt[2]);
            V gB = g * st, gA = g - gB;
            // Vertex j is the start of edge j and the end of edge j - 1.
            V c0 = s0 ? gA : (s2 ? gB : zero);
            V c1 = s1 ? gA : (s0 ? gB : zero);
            V c2 = s2 ? gA : (s1 ? gB : zero);
            acx[0] += c0 * sx;
            acy[0] += c0 * sy;
            acx[1] += c1 * sx;
            acy[1] += c1 * sy;
            acx[2] += c2 * sx;
            acy[2] += c2 * sy;
        }
        for (int j = 0; j < 3; ++j) {
            T* g = gv + faces[f * 3 + j] * 3;
            g[0] += k_scale * hsum<T>(acx[j]);
            g[1] += k_scale * hsum<T>(acy[j]);
            if (TEX) g[2] += hsum<T>(acz[j]);
        }
    }
}

template <class T>
void backward(const SRParams& P, const int64_t* faces, const Context<T>& cx, const T* tex, const T* g_alpha,
              const T* g_rgb, const T* logt, const T* zmin, const T* den, const T* rgb, T* g_verts, T* g_tex) {
    const int nts = n_tiles_side(P), nt = nts * nts;
    const bool textured = tex != nullptr && P.T > 0;
    const bool colour = textured && g_rgb != nullptr;
    const int nth = std::max(1, P.nthreads);
    // Whole batch elements per thread when there are enough of them: vertex gradients and per-batch texel
    // gradients then have one writer each. Otherwise (b, tile) units with per-thread gradient buffers.
    const bool by_b = P.B >= nth;
    const int64_t nv = (int64_t)P.B * P.V * 3;
    const int64_t ntex = colour ? (int64_t)P.n_tex * P.F * P.T * P.T * P.C : 0;
    const bool vbuf = nth > 1 && !by_b;
    const bool tbuf = colour && nth > 1 && (!by_b || (P.n_tex == 1 && P.B > 1));
    // Per-thread buffers are private until the final sum, which assigns (so nothing needs zeroing before).
    std::vector<T> vbufs(vbuf ? nv * nth : 0), tbufs(tbuf ? ntex * nth : 0);
    const int64_t nvb = (int64_t)P.V * 3, ntb = (int64_t)P.F * P.T * P.T * P.C;
    auto unit = [&](TileBuffers<T>& tb, int b, int tile, T* gvt, T* gtt) {
        T* gvb = gvt + (int64_t)b * P.V * 3;
        const FaceData<T>* fd = cx.fd[b].data();
        const int64_t* off = cx.offsets[b].data();
        const int32_t* ent = cx.entries[b].data();
        if (textured)
            backward_unit<T, true>(P, faces, fd, off, ent, tex, g_alpha, g_rgb, logt, zmin, den, rgb, b, tile, tb,
                                   gvb, gtt);
        else
            backward_unit<T, false>(P, faces, fd, off, ent, tex, g_alpha, g_rgb, logt, zmin, den, rgb, b, tile, tb,
                                    gvb, gtt);
    };
#pragma omp parallel num_threads(nth)
    {
        int tid = 0;
#ifdef _OPENMP
        tid = omp_get_thread_num();
#endif
        TileBuffers<T> tb;
        init_buffers<T>(P, tb, textured);
        T* gvt = vbuf ? vbufs.data() + nv * tid : g_verts;
        T* gtt = tbuf ? tbufs.data() + ntex * tid : g_tex;
        if (by_b) {
            // The owner of b zeroes and fills its vertex gradients (and its texels' unless they are shared), so
            // no barrier is needed; the order within b is fixed, so results do not depend on scheduling.
            if (tbuf) {
#pragma omp for schedule(static, 1) nowait
                for (int b = 0; b < P.B; ++b) {
                    std::fill(g_verts + b * nvb, g_verts + (b + 1) * nvb, (T)0);
                    for (int tile = 0; tile < nt; ++tile) unit(tb, b, tile, gvt, gtt);
                }
            } else {
                // Without per-thread buffers a shared texture means a single thread.
                if (colour && P.n_tex != P.B) std::fill(g_tex, g_tex + ntex, (T)0);
#pragma omp for schedule(dynamic, 1) nowait
                for (int b = 0; b < P.B; ++b) {
                    std::fill(g_verts + b * nvb, g_verts + (b + 1) * nvb, (T)0);
                    if (colour && P.n_tex == P.B) std::fill(g_tex + b * ntb, g_tex + (b + 1) * ntb, (T)0);
                    for (int tile = 0; tile < nt; ++tile) unit(tb, b, tile, gvt, gtt);
                }
            }
        } else {
            if (!vbuf) std::fill(g_verts, g_verts + nv, (T)0);  // one thread
            if (colour && !tbuf) std::fill(g_tex, g_tex + ntex, (T)0);
#pragma omp for schedule(static, 1) nowait
            for (int64_t u = 0; u < (int64_t)P.B * nt; ++u) unit(tb, (int)(u / nt), (int)(u % nt), gvt, gtt);
        }
        if (vbuf || tbuf) {
#pragma omp barrier
            // Sum the per-thread buffers in thread order, so that the result does not depend on scheduling.
            if (vbuf) {
#pragma omp for schedule(static)
                for (int64_t i = 0; i < nv; ++i) {
                    T sum = 0;
                    for (int t = 0; t < nth; ++t) sum += vbufs[nv * t + i];
                    g_verts[i] = sum;
                }
            }
            if (tbuf) {
#pragma omp for schedule(static)
                for (int64_t i = 0; i < ntex; ++i) {
                    T sum = 0;
                    for (int t = 0; t < nth; ++t) sum += tbufs[ntex * t + i];
                    g_tex[i] = sum;
                }
            }
        }
    }
}

}  // namespace

extern "C" {

// sr_forward returns a context for sr_backward (free it with sr_free), or null when keep is 0.
#define SR_DEFINE(SUF, T)                                                                                          \
    void* sr_forward_##SUF(const SRParams* P, const T* verts, const int64_t* faces, const T* tex, T* alpha,        \
                           T* logt, T* rgb, T* zmin, T* den, int64_t* pairs, int keep) {                          \
        Context<T>* cx = new Context<T>();                                                                         \
        *pairs = forward<T>(*P, verts, faces, tex, alpha, logt, rgb, zmin, den, *cx);                              \
        if (!keep) {                                                                                               \
            delete cx;                                                                                             \
            return nullptr;                                                                                        \
        }                                                                                                          \
        return cx;                                                                                                 \
    }                                                                                                              \
    void sr_backward_##SUF(const SRParams* P, const void* cx, const int64_t* faces, const T* tex, const T* g_alpha, \
                           const T* g_rgb, const T* logt, const T* zmin, const T* den, const T* rgb, T* g_verts,   \
                           T* g_tex) {                                                                             \
        backward<T>(*P, faces, *(const Context<T>*)cx, tex, g_alpha, g_rgb, logt, zmin, den, rgb, g_verts, g_tex); \
    }                                                                                                              \
    void sr_free_##SUF(void* cx) { delete (Context<T>*)cx; }

SR_DEFINE(f32, float)
SR_DEFINE(f64, double)

}  // extern "C"

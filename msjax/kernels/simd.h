// AVX2/FMA building blocks of msjax's attention kernels: the register tile
// that every product runs on, exp2 and horizontal reductions.
#ifndef MSJAX_KERNELS_SIMD_H_
#define MSJAX_KERNELS_SIMD_H_

#include <immintrin.h>

#include <cstdint>

namespace msjax {

constexpr int64_t kTileRows = 6;   // rows of the register tile
constexpr int64_t kLanes = 8;      // floats per AVX2 vector
constexpr int64_t kTileCols = 16;  // columns of the register tile: two vectors

// 2^x for x <= 0, to ~2 ulp: 2^round(x) times a degree-7 polynomial of the
// fraction in [-0.5, 0.5]. Below -126 it returns 2^-126 times that, which a
// sum of positive weights (the largest is 1) cannot tell from 0. Rounding
// may leave x a few ulp above 0 (a log-sum-exp a hair below its row's
// peak): that stays exact too.
inline __m256 Exp2NonPositive(__m256 x) {
  x = _mm256_max_ps(x, _mm256_set1_ps(-126.0f));
  const __m256 n = _mm256_round_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  const __m256 f = _mm256_sub_ps(x, n);
  // ln(2)^k / k!, k = 7 .. 1: e^(f ln 2).
  __m256 p = _mm256_set1_ps(1.5252733804059840e-05f);
  p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(1.5403530393381608e-04f));
  p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(1.3333558146428443e-03f));
  p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(9.6181291076284772e-03f));
  p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(5.5504108664821580e-02f));
  p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(2.4022650695910071e-01f));
  p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(6.9314718055994531e-01f));
  p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(1.0f));
  const __m256i exponent = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(p, _mm256_castsi256_ps(exponent));
}

inline float HorizontalMax(__m256 x) {
  __m128 m = _mm_max_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps(x, 1));
  m = _mm_max_ps(m, _mm_movehl_ps(m, m));
  m = _mm_max_ss(m, _mm_movehdup_ps(m));
  return _mm_cvtss_f32(m);
}

inline float HorizontalSum(__m256 x) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps(x, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_movehdup_ps(s));
  return _mm_cvtss_f32(s);
}

// The register tile of every product, 6 rows x 16 columns:
// c[r * c_stride + 0..16) = sum_{t < count} a[r * a_row + t * a_step] b[t * b_stride + 0..16),
// written over c or added to it (`accumulate`). a is read one float at a
// time (broadcast), so it may be a matrix or its transpose (a_row = 1);
// b's 16 columns are contiguous. 12 accumulators, 2 b vectors and a
// broadcast fill 15 of AVX2's 16 registers; GCC 12 keeps them all there
// (checked in the assembly: a spilled accumulator halved the speed).
__attribute__((always_inline)) inline void Tile(const float* a, int64_t a_row, int64_t a_step, const float* b, int64_t b_stride,
                 int64_t count, float* c, int64_t c_stride, bool accumulate) {
  __m256 acc[kTileRows][2];
  for (int64_t r = 0; r < kTileRows; ++r) {
    acc[r][0] = accumulate ? _mm256_loadu_ps(c + r * c_stride) : _mm256_setzero_ps();
    acc[r][1] = accumulate ? _mm256_loadu_ps(c + r * c_stride + kLanes) : _mm256_setzero_ps();
  }
  for (int64_t t = 0; t < count; ++t) {
    const __m256 b0 = _mm256_loadu_ps(b + t * b_stride);
    const __m256 b1 = _mm256_loadu_ps(b + t * b_stride + kLanes);
    for (int64_t r = 0; r < kTileRows; ++r) {
      const __m256 art = _mm256_broadcast_ss(a + r * a_row + t * a_step);
      acc[r][0] = _mm256_fmadd_ps(art, b0, acc[r][0]);
      acc[r][1] = _mm256_fmadd_ps(art, b1, acc[r][1]);
    }
  }
  for (int64_t r = 0; r < kTileRows; ++r) {
    _mm256_storeu_ps(c + r * c_stride, acc[r][0]);
    _mm256_storeu_ps(c + r * c_stride + kLanes, acc[r][1]);
  }
}

}  // namespace msjax

#endif  // MSJAX_KERNELS_SIMD_H_

// Four-lane float vectors (GCC / Clang vector extensions: SSE on any x86-64, NEON on arm64).
#pragma once

#include <cstdint>
#include <cstring>

#if defined(__GNUC__) || defined(__clang__)
#define SPATIAL_HAVE_V4 1
namespace spatial {
typedef float v4f __attribute__((vector_size(16)));
typedef int32_t v4i __attribute__((vector_size(16)));

inline v4f load4(const float* p) {
  v4f v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline void store4(float* p, v4f v) { std::memcpy(p, &v, sizeof v); }
inline v4f abs4(v4f x) {
  const v4i m = {0x7fffffff, 0x7fffffff, 0x7fffffff, 0x7fffffff};
  return (v4f)((v4i)x & m);
}
// x > 0 ? x : 0, lane-wise; a NaN gives 0
inline v4f pos4(v4f x) {
  const v4f zero = {0.0f, 0.0f, 0.0f, 0.0f};
  return (v4f)((v4i)x & (x > zero));
}
}  // namespace spatial
#endif

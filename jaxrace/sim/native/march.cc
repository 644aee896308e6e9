// Sphere tracing over a distance field with f1tenth_gym's exact early exit, for a flat batch of
// scans, on the CPU threads XLA gives it. Called through jax.ffi by jaxrace.sim.native.
//
// Inputs: sdf (S,) metres, every track's (h, w) grid (0 at obstacles and on its one-cell border)
// packed back to back; offset (T,) start of track k's grid in sdf; shape (T, 2) its [h, w]; map
// origin (T, 3) [x, y, yaw]; resolution (T,) m/cell; track id (N,); sensor (N, 3) [x, y, yaw]
// world; beam table (B, 3) [cos, sin, angle] of the beam angles (angle_table > 0: f1tenth_gym's
// quantised directions, recomputed per scan from the angle, as its parity fixtures were made).
// Output: ranges (N, B) metres, clipped to max_range.
// Each ray steps t += sdf(cell(t)) until the field reads 0 or t >= max_range (no step budget).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kLanes = 8;  // rays marched together per thread (their lookups overlap in memory)

struct Map {
  const float* sdf;
  int64_t h, w;
  float ox, oy, c, s, inv_res;
};

// floor for the cell index without a libm call (the baseline x86-64 target has no SSE4.1
// round instruction): truncate, then step down for negative non-integers
inline int64_t FloorToInt(float x) {
  int64_t i = static_cast<int64_t>(x);
  return i - static_cast<int64_t>(static_cast<float>(i) > x);
}

inline float Lookup(const Map& m, float pc, float pr, float dc, float dr, float t) {
  int64_t col = FloorToInt(pc + t * dc);
  int64_t row = FloorToInt(pr + t * dr);
  col = std::min<int64_t>(std::max<int64_t>(col, 0), m.w - 1);
  row = std::min<int64_t>(std::max<int64_t>(row, 0), m.h - 1);
  return m.sdf[row * m.w + col];
}

void MarchScans(const float* sdf, const int32_t* offset, const int32_t* shape,
                const float* origin, const float* res, const int32_t* tid, const float* sensor,
                const float* table, float* out, int64_t t_count, int64_t b, float max_range,
                int64_t quant, int64_t lo, int64_t hi, int64_t* unfinished) {
  int64_t left = 0;
  for (int64_t n = lo; n < hi; ++n) {
    int64_t k = std::min<int64_t>(std::max<int64_t>(tid[n], 0), t_count - 1);
    Map m{sdf + offset[k], shape[2 * k], shape[2 * k + 1], origin[3 * k], origin[3 * k + 1],
          std::cos(origin[3 * k + 2]), std::sin(origin[3 * k + 2]), 1.0f / res[k]};
    float dx = sensor[3 * n] - m.ox, dy = sensor[3 * n + 1] - m.oy;
    float pc = (dx * m.c + dy * m.s) * m.inv_res + 1.0f;
    float pr = (-dx * m.s + dy * m.c) * m.inv_res + 1.0f;
    float cy = std::cos(sensor[3 * n + 2]), sy = std::sin(sensor[3 * n + 2]);
    float d0 = Lookup(m, pc, pr, 0.f, 0.f, 0.f);  // every beam starts in the sensor's cell
    float* o = out + n * b;
    for (int64_t j0 = 0; j0 < b; j0 += kLanes) {
      int lanes = static_cast<int>(std::min<int64_t>(kLanes, b - j0));
      float dc[kLanes], dr[kLanes], t[kLanes], d[kLanes];
      for (int l = 0; l < lanes; ++l) {
        float ca = table[3 * (j0 + l)], sa = table[3 * (j0 + l) + 1];
        float ux = cy * ca - sy * sa, uy = sy * ca + cy * sa;  // beam direction, world frame
        if (quant > 0) {
          const float two_pi = 6.283185307179586f;
          float th = std::fmod(sensor[3 * n + 2] + table[3 * (j0 + l) + 2], two_pi);
          if (th < 0.f) th += two_pi;
          float q = std::floor(th * (static_cast<float>(quant) / two_pi)) *
                    (two_pi / static_cast<float>(quant - 1));
          ux = std::cos(q);
          uy = std::sin(q);
        }
        dc[l] = (ux * m.c + uy * m.s) * m.inv_res;
        dr[l] = (-ux * m.s + uy * m.c) * m.inv_res;
        t[l] = 0.f;
        d[l] = d0;
      }
      // a safety cap far above any real ray (a ray gains >= one cell per few steps)
      for (int it = 0; it < 100000; ++it) {
        bool any = false;
        for (int l = 0; l < lanes; ++l) {
          if (d[l] > 0.f && t[l] < max_range) {
            t[l] += d[l];
            d[l] = Lookup(m, pc, pr, dc[l], dr[l], t[l]);
            any = true;
          }
        }
        if (!any) break;
      }
      for (int l = 0; l < lanes; ++l) {
        if (d[l] > 0.f && t[l] < max_range) ++left;
        o[j0 + l] = std::min(t[l], max_range);
      }
    }
  }
  *unfinished = left;
}

ffi::Error MarchImpl(ffi::Buffer<ffi::F32> sdf, ffi::Buffer<ffi::S32> offset,
                     ffi::Buffer<ffi::S32> shape, ffi::Buffer<ffi::F32> origin,
                     ffi::Buffer<ffi::F32> res, ffi::Buffer<ffi::S32> tid,
                     ffi::Buffer<ffi::F32> sensor, ffi::Buffer<ffi::F32> table,
                     ffi::ResultBuffer<ffi::F32> out, ffi::ResultBuffer<ffi::S32> unfinished,
                     float max_range, int64_t threads, int64_t angle_table) {
  int64_t cells = static_cast<int64_t>(sdf.element_count());
  int64_t t_count = static_cast<int64_t>(offset.element_count());
  if (t_count < 1 || static_cast<int64_t>(shape.element_count()) != 2 * t_count ||
      static_cast<int64_t>(origin.element_count()) != 3 * t_count ||
      static_cast<int64_t>(res.element_count()) != t_count)
    return ffi::Error::InvalidArgument(
        "need offset (T,), shape (T, 2), origin (T, 3) and resolution (T,) with T >= 1");
  const int32_t* off = offset.typed_data();
  const int32_t* shp = shape.typed_data();
  for (int64_t k = 0; k < t_count; ++k) {
    int64_t h = shp[2 * k], w = shp[2 * k + 1];
    if (off[k] < 0 || h < 1 || w < 1 || off[k] + h * w > cells)
      return ffi::Error::InvalidArgument("a track's grid (offset, shape) lies outside the sdf");
  }
  int64_t n = static_cast<int64_t>(tid.element_count());
  int64_t b = static_cast<int64_t>(table.element_count() / 3);
  if (static_cast<int64_t>(sensor.element_count()) != 3 * n ||
      static_cast<int64_t>(out->element_count()) != n * b)
    return ffi::Error::InvalidArgument("sensor must be (N, 3) and the output (N, B)");
  int64_t nt = std::max<int64_t>(1, std::min<int64_t>(threads, (n * b) / 2048));
  nt = std::min<int64_t>(nt, std::max<int64_t>(n, 1));
  std::vector<int64_t> left(nt, 0);
  auto run = [&](int64_t i) {
    int64_t lo = n * i / nt, hi = n * (i + 1) / nt;
    MarchScans(sdf.typed_data(), off, shp, origin.typed_data(), res.typed_data(),
               tid.typed_data(), sensor.typed_data(), table.typed_data(), out->typed_data(),
               t_count, b, max_range, angle_table, lo, hi, &left[i]);
  };
  if (nt == 1) {
    run(0);
  } else {
    std::vector<std::thread> pool;
    for (int64_t i = 1; i < nt; ++i) pool.emplace_back(run, i);
    run(0);
    for (auto& th : pool) th.join();
  }
  int64_t total = 0;
  for (int64_t v : left) total += v;
  unfinished->typed_data()[0] = static_cast<int32_t>(total);
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxraceMarch, MarchImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Attr<float>("max_range")
                                  .Attr<int64_t>("threads")
                                  .Attr<int64_t>("angle_table"));

/* The law's input checks: 9 arbitrary raw inputs. Any input the law reads beyond its envelope
 * (or INT32_MIN, or |x - x_d| > x_err) gives tau 0 with ENVELOPE (INT32_MIN also REJECTED);
 * otherwise |tau| <= UPRISE_TAU_LIMIT. phi_ahead is read only by a law with a slope preview
 * (UPRISE_LAW_PREVIEW); without one it is ignored whatever its value. ASan/UBSan catch overflow
 * and out-of-bounds table reads. */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "uprise_law.h"

static int64_t mag(int32_t v) { return v < 0 ? -(int64_t)v : (int64_t)v; }

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    enum { N = 9 };
    static const int64_t env[N] = {UPRISE_ENV_X, UPRISE_ENV_XDOT, UPRISE_ENV_THETA, UPRISE_ENV_THETADOT,
                                   UPRISE_ENV_X_D, UPRISE_ENV_XDOT_D, UPRISE_ENV_XDDOT_D, UPRISE_ENV_PHI,
                                   UPRISE_ENV_PHI_AHEAD};
#ifdef UPRISE_LAW_PREVIEW
    const int n_read = N;
#else
    const int n_read = N - 1;                 /* phi_ahead: not read */
#endif
    int32_t v[N] = {0};
    if (size < 4 * N) return 0;
    for (int i = 0; i < N; i++) {
        uint32_t u = (uint32_t)data[4 * i] | ((uint32_t)data[4 * i + 1] << 8) |
                     ((uint32_t)data[4 * i + 2] << 16) | ((uint32_t)data[4 * i + 3] << 24);
        /* bias half the inputs into the envelope, so the law's arithmetic runs too */
        int32_t s = (int32_t)u;
        v[i] = (data[(4 * N) % size] >> (i % 8)) & 1u ? (int32_t)(s % (int32_t)(env[i] + 1)) : s;
    }
    uprise_law_in_t in = {v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8]};
    uprise_law_out_t out;
    uprise_law_step(&in, &out);
    int outside = 0, rejected = 0;
    for (int i = 0; i < n_read; i++) {
        rejected |= v[i] == INT32_MIN;
        outside |= mag(v[i]) > env[i];
    }
    int64_t e = (int64_t)v[0] - (int64_t)v[4];
    outside |= (e < 0 ? -e : e) > (int64_t)UPRISE_ENV_X_ERR;
    if (outside || rejected) {
        if (out.tau != 0 || !(out.flags & UPRISE_FLAG_ENVELOPE)) abort();
        if (rejected && !(out.flags & UPRISE_FLAG_REJECTED)) abort();
    } else if (out.flags & (UPRISE_FLAG_ENVELOPE | UPRISE_FLAG_REJECTED)) {
        abort();                              /* an input inside the envelope was refused */
    }
    if (mag(out.tau) > (int64_t)UPRISE_TAU_LIMIT) abort();
    return 0;
}

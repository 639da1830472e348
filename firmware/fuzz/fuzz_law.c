/* The law's input checks: 8 arbitrary raw inputs. Any input beyond its envelope (or INT32_MIN,
 * or |x - x_d| > x_err) gives tau 0 with ENVELOPE (INT32_MIN also REJECTED); otherwise
 * |tau| <= UPRISE_TAU_LIMIT. ASan/UBSan catch overflow and out-of-bounds table reads. */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "uprise_law.h"

static int64_t mag(int32_t v) { return v < 0 ? -(int64_t)v : (int64_t)v; }

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static const int64_t env[8] = {UPRISE_ENV_X, UPRISE_ENV_XDOT, UPRISE_ENV_THETA, UPRISE_ENV_THETADOT,
                                   UPRISE_ENV_X_D, UPRISE_ENV_XDOT_D, UPRISE_ENV_XDDOT_D, UPRISE_ENV_PHI};
    int32_t v[8] = {0};
    if (size < 32) return 0;
    for (int i = 0; i < 8; i++) {
        uint32_t u = (uint32_t)data[4 * i] | ((uint32_t)data[4 * i + 1] << 8) |
                     ((uint32_t)data[4 * i + 2] << 16) | ((uint32_t)data[4 * i + 3] << 24);
        /* bias half the inputs into the envelope, so the law's arithmetic runs too */
        int32_t s = (int32_t)u;
        v[i] = (data[32 % size] >> (i % 8)) & 1u ? (int32_t)(s % (int32_t)(env[i] + 1)) : s;
    }
    uprise_law_in_t in = {v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7]};
    uprise_law_out_t out;
    uprise_law_step(&in, &out);
    int outside = 0, rejected = 0;
    for (int i = 0; i < 8; i++) {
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

/* The compact classic profile's on-board decoding (docs/protocol.md, "Compact profile").
 *
 * A SENSE frame carries what the MCU of a real robot samples itself each control period:
 * a 16-bit wrapping wheel-encoder count and the IMU's 16-bit tilt and rate. The set-points
 * arrive rarely (REF_TRAJ, REF_SLOPE) and are held and extrapolated here. From them this
 * module makes the law's eight inputs, in the law's Q formats, in integer arithmetic only:
 *
 *   x       odometry: the count's signed 16-bit difference accumulated (the robot moves far
 *           less than half a wrap, 3.1 cm at 2^-20 m, in the periods between two SENSEs)
 *   xdot    second-order backward difference (3 x_k - 4 x_k-1 + x_k-2) / 2T of consecutive
 *           samples; first-order (x_k - x_j) / dT over a gap of d periods or with one sample;
 *           0 on the first sample after RESET (arming declares the robot at rest)
 *   x_d, xdot_d, xddot_d   x_d0 + v_d0 nT + a (nT)^2 / 2,  v_d0 + a nT,  a
 *           (n: periods from the anchor, a REF frame, to this SENSE: 0 for the SENSE right
 *           after it; counted by the SENSE counter's deltas)
 *   theta, thetadot, phi, phi_ahead   the 16-bit values shifted to the law's formats (exact)
 *
 * Every division rounds half away from zero; every result saturates to +-INT32_MAX (never
 * INT32_MIN, the law's "no value"). The harness reproduces this bit for bit (hil/compact.py;
 * tests/test_compact.py compares the two on random frame sequences). Header-only: used by
 * firmware/app/app.c and by the harness's compiled loop. Needs uprise_proto.h first.
 */
#ifndef UPRISE_COMPACT_H
#define UPRISE_COMPACT_H
#include <stdint.h>

typedef struct {
    int32_t x, xdot, theta, thetadot, x_d, xdot_d, xddot_d, phi, phi_ahead;
} uprise_compact_in_t;

typedef struct {
    uint32_t hz;              /* control rate */
    uint32_t max_age;         /* periods a set-point anchor stays valid (hz / 4: 250 ms) */
    int32_t x0, x1;           /* newest and previous position, Q_x */
    uint8_t n_x;              /* consecutive samples held: 0 (after reset), 1, 2 */
    uint16_t enc;             /* the newest count */
    int32_t xd0, vd0, ad, phi, phi_ahead; /* the set-point anchor, law formats */
    uint32_t n;               /* periods since the anchor (saturates) */
    uint8_t have_traj, have_slope;
} uprise_compact_t;

#define UPRISE__I32_LIM 2147483647LL
/* The arithmetic is called from several places: one copy of it, not one per call (flash). */
#if defined(__GNUC__)
#define UPRISE__ONCE static __attribute__((noinline, unused))
#else
#define UPRISE__ONCE static
#endif

static inline int32_t uprise__sat32(int64_t v)
{
    return (int32_t)((v > UPRISE__I32_LIM) ? UPRISE__I32_LIM : ((v < -UPRISE__I32_LIM) ? -UPRISE__I32_LIM : v));
}

/* a / b rounded half away from zero, b > 0 (C division truncates toward zero). */
UPRISE__ONCE int64_t uprise__rdiv(int64_t a, int64_t b)
{
    int64_t q = a / b;
    int64_t r = a % b;
    int64_t ar = (r < 0) ? -r : r;
    if (2 * ar >= b) {
        q += (a < 0) ? -1 : 1;
    }
    return q;
}

/* round(num * 2^shift / div), div > 0, |num| < 2^62; saturated to the int32 range. */
UPRISE__ONCE int32_t uprise__scale(int64_t num, int shift, int64_t div)
{
    if (shift >= 0) {
        int64_t lim = INT64_C(0x3FFFFFFFFFFFFFFF) >> shift;
        if (num > lim || num < -lim) {
            return (num > 0) ? (int32_t)UPRISE__I32_LIM : (int32_t)-UPRISE__I32_LIM;
        }
        return uprise__sat32(uprise__rdiv(num * ((int64_t)1 << shift), div));
    }
    /* -shift <= 31 (Q formats are 0..31) and div <= 2 hz^2 <= 2^28 (hz <= 10 kHz): no overflow */
    return uprise__sat32(uprise__rdiv(num, div * ((int64_t)1 << -shift)));
}

static inline void uprise_compact_reset(uprise_compact_t *c, uint32_t hz)
{
    c->hz = hz;
    c->max_age = hz / 4u;
    c->x0 = 0;
    c->x1 = 0;
    c->n_x = 0u;
    c->enc = 0u;
    c->xd0 = 0;
    c->vd0 = 0;
    c->ad = 0;
    c->phi = 0;
    c->phi_ahead = 0;
    c->n = 0u;
    c->have_traj = 0u;
    c->have_slope = 0u;
}

/* The extrapolated set-points at the current n. */
UPRISE__ONCE void uprise__compact_ref(const uprise_compact_t *c, int32_t *x_d, int32_t *xdot_d)
{
    int64_t n = (int64_t)((c->n > 4095u) ? 4095u : c->n); /* |a| n^2 < 2^55 (beyond max_age anyway) */
    int64_t hz = (int64_t)c->hz;
    int64_t xv = uprise__scale((int64_t)c->vd0 * n, UPRISE_WIRE_Q_X_D - UPRISE_WIRE_Q_XDOT_D, hz);
    int64_t xa = uprise__scale((int64_t)c->ad * n * n, UPRISE_WIRE_Q_X_D - UPRISE_WIRE_Q_XDDOT_D, 2 * hz * hz);
    int64_t va = uprise__scale((int64_t)c->ad * n, UPRISE_WIRE_Q_XDOT_D - UPRISE_WIRE_Q_XDDOT_D, hz);
    *x_d = uprise__sat32((int64_t)c->xd0 + xv + xa);
    *xdot_d = uprise__sat32((int64_t)c->vd0 + va);
}

/* REF_TRAJ: a new anchor (position now, velocity now; the held acceleration stays). */
UPRISE__ONCE void uprise_compact_traj(uprise_compact_t *c, int32_t x_d, int16_t xdot_d)
{
    c->xd0 = x_d;
    c->vd0 = uprise__sat32((int64_t)xdot_d * ((int64_t)1 << UPRISE_SHIFT_REF_TRAJ_XDOT_D));
    c->n = 0u;
    c->have_traj = 1u;
}

/* REF_SLOPE: re-anchor at the current extrapolation, then the new acceleration and slopes. */
UPRISE__ONCE void uprise_compact_slope(uprise_compact_t *c, int16_t xddot_d, int16_t phi, int16_t phi_ahead)
{
    if (c->have_traj != 0u) {
        int32_t x_d = 0;
        int32_t v_d = 0;
        uprise__compact_ref(c, &x_d, &v_d);
        c->xd0 = x_d;
        c->vd0 = v_d;
        c->n = 0u;
    }
    c->ad = uprise__sat32((int64_t)xddot_d * ((int64_t)1 << UPRISE_SHIFT_REF_SLOPE_XDDOT_D));
    c->phi = uprise__sat32((int64_t)phi * ((int64_t)1 << UPRISE_SHIFT_REF_SLOPE_PHI));
    c->phi_ahead = uprise__sat32((int64_t)phi_ahead * ((int64_t)1 << UPRISE_SHIFT_REF_SLOPE_PHI_AHEAD));
    c->have_slope = 1u;
}

/* One SENSE, d >= 1 periods after the previous one (the E2E counter's delta). Fills *in;
 * returns 1, or 0 when no valid set-point is held (none since RESET, or older than max_age). */
UPRISE__ONCE int uprise_compact_sense(uprise_compact_t *c, uint32_t d, uint16_t enc, int16_t theta,
                                       int16_t thetadot, uprise_compact_in_t *in)
{
    int64_t hz = (int64_t)c->hz;
    int32_t x;
    int32_t v;
    if (c->n_x == 0u) {
        x = uprise__sat32((int64_t)(int16_t)enc * ((int64_t)1 << UPRISE_SHIFT_SENSE_ENC));
        v = 0;
        c->n_x = 1u;
    } else {
        int32_t step = (int32_t)(uint16_t)(enc - c->enc);
        step = (step >= 32768) ? step - 65536 : step;   /* the signed 16-bit difference */
        x = uprise__sat32((int64_t)c->x0 + (int64_t)step * ((int64_t)1 << UPRISE_SHIFT_SENSE_ENC));
        if (d == 1u && c->n_x >= 2u) {
            int64_t dd = 3 * (int64_t)x - 4 * (int64_t)c->x0 + (int64_t)c->x1;
            v = uprise__scale(dd * hz, UPRISE_WIRE_Q_XDOT - UPRISE_WIRE_Q_X, 2);
        } else {
            v = uprise__scale(((int64_t)x - (int64_t)c->x0) * hz, UPRISE_WIRE_Q_XDOT - UPRISE_WIRE_Q_X,
                              (int64_t)d);
        }
        c->n_x = (d == 1u) ? 2u : 1u;
    }
    c->x1 = c->x0;
    c->x0 = x;
    c->enc = enc;
    /* n is the anchor's age at this SENSE: a REF sets n = 0 for the SENSE that follows it;
     * periods lost in between (d > 1) count too. */
    if (c->n < 0xFFFFFFu) {
        c->n += d - 1u;
    }
    int fresh = c->have_traj != 0u && c->have_slope != 0u && c->n <= c->max_age;
    in->x = x;
    in->xdot = v;
    in->theta = uprise__sat32((int64_t)theta * ((int64_t)1 << UPRISE_SHIFT_SENSE_THETA));
    in->thetadot = uprise__sat32((int64_t)thetadot * ((int64_t)1 << UPRISE_SHIFT_SENSE_THETADOT));
    uprise__compact_ref(c, &in->x_d, &in->xdot_d);
    in->xddot_d = c->ad;
    in->phi = c->phi;
    in->phi_ahead = c->phi_ahead;
    if (c->n < 0xFFFFFFu) {
        c->n += 1u;
    }
    return fresh;
}

/* The law's torque (Q_tau int32) rounded to TORQUE_C's 16 bits, saturated. */
static inline int16_t uprise_compact_tau(int32_t tau)
{
    int64_t r = uprise__rdiv((int64_t)tau, (int64_t)1 << UPRISE_SHIFT_TORQUE_C_TAU);
    return (int16_t)((r > 32767) ? 32767 : ((r < -32767) ? -32767 : r));
}

/* TORQUE_C.status: fault code in bits 0-3, the law flags folded into bits 4-7. */
static inline uint8_t uprise_compact_status(uint8_t fault, uint32_t flags)
{
    uint8_t s = (uint8_t)(fault & 0x0Fu);
    s |= ((flags & UPRISE_LAWFLAG_SATURATED) != 0u) ? 0x10u : 0u;
    s |= ((flags & (UPRISE_LAWFLAG_ENVELOPE | UPRISE_LAWFLAG_REJECTED)) != 0u) ? 0x20u : 0u;
    s |= ((flags & UPRISE_LAWFLAG_OVERFLOW) != 0u) ? 0x40u : 0u;
    s |= ((flags & UPRISE_LAWFLAG_FRESH) != 0u) ? 0x80u : 0u;
    return s;
}

#endif

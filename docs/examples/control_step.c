/* The generated law inside your own firmware: one call per control period.
 * Built and run by tests/test_codegen_dropin.py against a freshly generated folder.
 *
 * Sensor values arrive as integers (encoder counts, IMU LSBs); scale them into the law's Q
 * formats with integer arithmetic only (no float on a Cortex-M3). The constants below are
 * an example robot's: 0.1 mm per encoder count, a gyro at 2^-12 rad/s per LSB. */
#include <stdint.h>
#include <stdio.h>

#include "uprise_law.h"

/* x [m] in Q(UPRISE_Q_X) from encoder counts of 0.1 mm: raw = counts * 2^Q / 10000 */
static int32_t x_from_counts(int32_t counts)
{
    return (int32_t)(((int64_t)counts << UPRISE_Q_X) / 10000);
}

/* a rate in Q(q) from a gyro LSB of 2^-12 rad/s: a shift (q >= 12 for every law format) */
static int32_t rate_from_lsb(int16_t lsb, int q)
{
    return (int32_t)((int64_t)lsb * ((int64_t)1 << (q - 12)));
}

/* Call this from your control-rate interrupt (UPRISE_CONTROL_HZ). It is pure: same inputs,
 * same output, no state; it takes a few hundred instructions (docs/fixed-point.md). */
int32_t control_step(int32_t enc_counts, int32_t enc_rate_counts_per_s, int32_t theta_raw, int16_t gyro_lsb,
                     const uprise_law_in_t *reference, uint32_t *flags)
{
    uprise_law_in_t in = *reference;          /* x_d, xdot_d, xddot_d, phi, phi_ahead from your planner
                                               * (phi_ahead = phi unless the law has a slope preview) */
    uprise_law_out_t out;
    in.x = x_from_counts(enc_counts);
    in.xdot = x_from_counts(enc_rate_counts_per_s) << (UPRISE_Q_XDOT - UPRISE_Q_X);
    in.theta = theta_raw;                     /* your attitude filter's output, Q(UPRISE_Q_THETA) */
    in.thetadot = rate_from_lsb(gyro_lsb, UPRISE_Q_THETADOT);
    uprise_law_step(&in, &out);
    *flags = out.flags;                       /* ENVELOPE/REJECTED: tau is 0 -- go to your safe state */
    return out.tau;                           /* N m in Q(UPRISE_Q_TAU): scale to your motor driver */
}

#ifdef UPRISE_EXAMPLE_MAIN
int main(void)
{
    const uprise_law_in_t ref = {0, 0, 0, 0, 0, 0, 0, 0, 0};
    uint32_t flags = 0;
    /* upright, at rest, on the reference: no torque needed */
    int32_t tau = control_step(0, 0, 0, 0, &ref, &flags);
    printf("%ld %lu\n", (long)tau, (unsigned long)flags);
    /* tilted forward by 0.1 rad: the law drives the wheels under the body */
    tau = control_step(0, 0, (int32_t)(0.1 * (1 << UPRISE_Q_THETA)), 0, &ref, &flags);
    printf("%ld %lu\n", (long)tau, (unsigned long)flags);
    return 0;
}
#endif

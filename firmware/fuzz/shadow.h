/* Shadow model for the fuzz targets (docs/faults.md "Fuzzing"): an independent statement of
 * the firmware's promises, checked on everything the application sends. A broken promise
 * abort()s, which libFuzzer reports as a crash and keeps the input.
 *
 *   S1  a TORQUE with tau != 0 only while a COMMIT (or STATE_FD) is being handled whose step is
 *       valid and fresh: four valid parts since the last COMMIT (or one valid STATE_FD), cmd 0/1,
 *       every input inside the envelope, |theta| <= THETA_FALL, no latched fault left (a valid
 *       step with cmd = 1 clears it), and the TORQUE echoes that COMMIT's seq;
 *   S2  |tau| <= UPRISE_TAU_LIMIT, and tau = 0 whenever the TORQUE carries a fault;
 *   S3  app_torque_command() != 0 only after a valid step, and 0 once UPRISE_TIMEOUT_TICKS ticks
 *       passed without one.
 *
 * app.c is compiled with -Dapp_on_frame=real_app_on_frame -Dapp_on_bad_frame=real_app_on_bad_frame
 * so every frame the link layers deliver passes through shadow_frame() first. */
#ifndef UPRISE_FUZZ_SHADOW_H
#define UPRISE_FUZZ_SHADOW_H
#include <stddef.h>
#include <stdint.h>

void shadow_reset(void);       /* app_init() and a fresh model */
void shadow_tick(void);        /* app_on_tick() and S3 */
void shadow_fail(const char *what);

/* Set by a target to pass every checked reply on (the serial target queues it for serlink). */
extern void (*shadow_forward)(uint32_t id, const uint8_t *data, uint8_t len);

/* The replies the app sent since the last call (TORQUE and STATUS records). */
extern unsigned shadow_torques, shadow_statuses;

/* Records delivered to the app (for the serial target's differential check). */
#define SHADOW_LOG_MAX 4096
typedef struct {
    uint32_t id;
    uint8_t len;
    uint8_t data[64];
} shadow_rec_t;
extern shadow_rec_t shadow_log[SHADOW_LOG_MAX];
extern size_t shadow_log_len;
extern unsigned shadow_bad_frames;

#endif

/* The firmware application (docs/interfaces.md s.3 and s.5): transport-agnostic, same
 * code on the STM32 boards and in the Linux host port. No heap, no unbounded loop. */
#ifndef UPRISE_APP_H
#define UPRISE_APP_H
#include <stdint.h>

/* boot_fault: UPRISE_FAULT_NONE, or WATCHDOG / HARDFAULT when the board found that the
 * last reset came from the IWDG or from a fault handler; such a fault latches. */
void app_init(uint8_t boot_fault);

/* One received frame (CAN frame or serial record). Validated here: unknown id or
 * len != UPRISE_FRAME_LEN (UPRISE_LEN_STATE_FD = 48 for the CAN FD STATE_FD) or a bad
 * field -> fault BAD_FRAME, frame ignored. data holds len bytes. */
void app_on_frame(uint32_t id, const uint8_t *data, uint8_t len);

/* The link layer dropped something it could not decode (CRC, COBS, overrun, bus error). */
void app_on_bad_frame(void);

/* Control tick, called UPRISE_CONTROL_HZ times per second. */
void app_on_tick(void);

/* Torque the drive must apply now (raw, UPRISE_Q_TAU): 0 in every fault state. A board
 * with a motor driver applies this; the HIL builds only report it. */
int32_t app_torque_command(void);

/* Current fault code (latched first, else transient). */
uint8_t app_fault(void);

/* Provided by the board or host port: send one 8-byte (classic) frame on the active link. */
void transport_send(uint32_t id, const uint8_t *data, uint8_t len);

#endif

/* Which SocketCAN reads the host port hands to the application (the bxCAN filter banks do the
 * same in silicon): a whole classic frame (CAN_MTU bytes) or, with --fd, a whole FD frame
 * (CANFD_MTU), a standard data frame (no EFF/RTR/ERR flag, no id bit above the 11 of a standard
 * id) and a length that fits the frame type. Everything else is a BAD_FRAME. A header of its own
 * so the fuzz target checks it. The id-bits rule was found by that target: a raw socket passes a
 * can_id such as 0x8120 with EFF clear, CAN_RAW_FILTER's masked compare lets it through as 0x120,
 * and masking it to 11 bits made a frame no bus can carry a valid STATE_X. */
#ifndef UPRISE_CANFRAME_H
#define UPRISE_CANFRAME_H
#include <stddef.h>
#include <stdint.h>
#include <linux/can.h>

static inline int canframe_accept(long nread, uint32_t can_id, uint8_t len, int fd_enabled)
{
    int ok_size = nread == (long)CAN_MTU || (fd_enabled && nread == (long)CANFD_MTU);
    size_t max_len = (nread == (long)CANFD_MTU) ? (size_t)CANFD_MAX_DLEN : (size_t)CAN_MAX_DLEN;
    return ok_size && (can_id & ~(uint32_t)CAN_SFF_MASK) == 0u && (size_t)len <= max_len;
}

#endif

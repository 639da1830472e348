/* The host port's SocketCAN acceptance (hostport/canframe.h) in front of the application:
 * a raw read (size, can_id with flags, len, data) is accepted only as a standard data frame of
 * a length that fits; accepted frames go to the app under the shadow model, the others count
 * as bad frames, exactly as hostport/main.c does. */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "app.h"
#include "canframe.h"
#include "shadow.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    size_t i = 0;
    shadow_reset();
    while (i + 8 <= size) {
        static const long sizes[4] = {(long)CAN_MTU, (long)CANFD_MTU, 8, 0};
        long nread = (data[i] & 0x80u) ? (long)(int8_t)data[i + 1] : sizes[data[i] & 3u];
        int fd = (data[i] >> 2) & 1u;
        uint32_t can_id = (uint32_t)data[i + 2] | ((uint32_t)data[i + 3] << 8) | ((uint32_t)data[i + 4] << 16) |
                          ((uint32_t)data[i + 5] << 24);
        if (data[i] & 0x40u) can_id &= 0x7FFu | 0x120u;   /* mostly plausible ids */
        uint8_t len = data[i + 6];
        unsigned ticks = data[i + 7] & 3u;
        i += 8;
        uint8_t buf[CANFD_MAX_DLEN];
        memset(buf, 0, sizeof buf);
        size_t take = size - i < CANFD_MAX_DLEN ? size - i : CANFD_MAX_DLEN;
        if (take > len) take = len;
        memcpy(buf, data + i, take);
        i += take;
        int ok = canframe_accept(nread, can_id, len, fd);
        if (ok) {
            if ((can_id & ~0x7FFu) != 0u) abort();
            if (len > (nread == (long)CANFD_MTU ? 64u : 8u)) abort();
            if (!fd && nread != (long)CAN_MTU) abort();
            app_on_frame(can_id & CAN_SFF_MASK, buf, len);
        } else {
            app_on_bad_frame();
        }
        for (unsigned t = 0; t < ticks; t++) shadow_tick();
    }
    return 0;
}

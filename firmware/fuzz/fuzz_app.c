/* The application's frame handling (the CAN path: any id, any length up to 64, STATE_FD)
 * and its tick: an op stream, every reply and the drive torque checked by the shadow model.
 * Ids are drawn mostly from the protocol's own so that valid steps happen often; with op bit 3
 * on a right-length COMMIT / STATE_FD gets a valid E2E header (the counter is the fuzzer's) and
 * COMMIT.parts_crc over the last parts delivered, so authentic steps are reached too. Id 6 is
 * a group: the next byte picks STATE_FD (0) or the compact profile's SENSE (1), REF_TRAJ (2),
 * REF_SLOPE (3), CONTROL (4) (protected alike when op bit 3 is on). */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "app.h"
#include "shadow.h"
#include "uprise_proto.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static const uint32_t ids[8] = {UPRISE_ID_STATE_X, UPRISE_ID_STATE_TH, UPRISE_ID_REF_X, UPRISE_ID_REF_A,
                                    UPRISE_ID_REF_P, UPRISE_ID_COMMIT, 1u, 0u};
    static const uint32_t group_ids[8] = {UPRISE_ID_STATE_FD, UPRISE_ID_SENSE, UPRISE_ID_REF_TRAJ,
                                          UPRISE_ID_REF_SLOPE, UPRISE_ID_CONTROL, UPRISE_ID_STATE_FD,
                                          UPRISE_ID_SENSE, UPRISE_ID_SENSE};
    size_t i = 0;
    uint8_t parts[UPRISE_E2E_PARTS_LEN];
    memset(parts, 0, sizeof parts);
    shadow_reset();
    while (i < size) {
        uint8_t op = data[i++];
        if ((op & 0xC0u) == 0xC0u) {          /* 1..64 ticks */
            for (unsigned t = 0; t <= (op & 0x3Fu); t++) shadow_tick();
            continue;
        }
        uint32_t id = ids[op & 7u];
        if (id == 0u) {                       /* any 11-bit id */
            if (i + 2 > size) break;
            id = (uint32_t)(data[i] | (data[i + 1] << 8)) & 0x7FFu;
            i += 2;
        } else if (id == 1u) {                /* STATE_FD or the compact profile */
            if (i >= size) break;
            id = group_ids[data[i++] & 7u];
        }
        uint8_t len;
        int protect = 0;
        if ((op & 0x30u) == 0u) {             /* mostly the right length */
            protect = (op & 0x08u) != 0u;
            len = id == UPRISE_ID_STATE_FD ? 48u : (id == UPRISE_ID_CONTROL ? 3u : 8u);
        } else {
            if (i >= size) break;
            len = (uint8_t)(data[i++] % 65u);
        }
        uint8_t buf[64];
        memset(buf, 0, sizeof buf);
        size_t take = size - i < len ? size - i : len;
        memcpy(buf, data + i, take);
        i += take;
        if (id >= UPRISE_ID_STATE_X && id <= UPRISE_ID_REF_A && len == 8u) {
            memcpy(&parts[8u * (id - UPRISE_ID_STATE_X)], buf, 8u);
        } else if (id == UPRISE_ID_REF_P && len == 8u) {
            if (protect) {
                memset(&buf[4], 0, 4u);        /* reserved bytes: 0, as an authentic sender writes them */
            }
            memcpy(&parts[32], buf, 4u);
        }
        if (protect && id == UPRISE_ID_COMMIT) {
            uint16_t c = uprise_parts_crc(parts);
            buf[5] = (uint8_t)(c & 0xFFu);
            buf[6] = (uint8_t)(c >> 8);
            uprise_e2e_protect_commit(buf, (uint8_t)(buf[1] % 15u));
        } else if (protect && id == UPRISE_ID_STATE_FD) {
            uprise_e2e_protect_state_fd(buf, buf[2]);
        } else if (protect && id == UPRISE_ID_SENSE) {
            uprise_e2e_protect_sense(buf, (uint8_t)(buf[1] % 15u));
        } else if (protect && id == UPRISE_ID_REF_TRAJ) {
            uprise_e2e_protect_ref_traj(buf, (uint8_t)(buf[1] % 15u));
        } else if (protect && id == UPRISE_ID_REF_SLOPE) {
            uprise_e2e_protect_ref_slope(buf, (uint8_t)(buf[1] % 15u));
        } else if (protect && id == UPRISE_ID_CONTROL) {
            uprise_e2e_protect_control(buf, (uint8_t)(buf[1] % 15u));
        }
        app_on_frame(id, buf, len);
    }
    return 0;
}

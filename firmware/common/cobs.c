#include "cobs.h"

size_t cobs_encode(const uint8_t *src, size_t len, uint8_t *dst, size_t cap)
{
    if (cap < COBS_MAX_ENCODED(len)) {
        return 0u;
    }
    size_t code_pos = 0u; /* where the current block's code byte goes */
    size_t out = 1u;
    uint8_t code = 1u;
    for (size_t i = 0u; i < len; i++) {
        if (src[i] == 0u) {
            dst[code_pos] = code;
            code_pos = out++;
            code = 1u;
        } else {
            dst[out++] = src[i];
            code++;
            if (code == 0xFFu && i + 1u < len) { /* a full 254-byte block: no implied zero after it;
                                                   * at the very end no empty block (canonical form) */
                dst[code_pos] = code;
                code_pos = out++;
                code = 1u;
            }
        }
    }
    dst[code_pos] = code;
    return out;
}

int cobs_decode(const uint8_t *src, size_t len, uint8_t *dst, size_t cap)
{
    size_t in = 0u;
    size_t out = 0u;
    while (in < len) {
        uint8_t code = src[in++];
        if (code == 0u) {
            return -1;
        }
        size_t n = (size_t)code - 1u;
        if (n > len - in || out + n > cap) {
            return -1;
        }
        for (size_t k = 0u; k < n; k++) {
            uint8_t b = src[in++];
            if (b == 0u) {
                return -1;
            }
            dst[out++] = b;
        }
        if (code != 0xFFu && in < len) { /* an implied zero between blocks */
            if (out >= cap) {
                return -1;
            }
            dst[out++] = 0u;
        }
    }
    return (int)out;
}

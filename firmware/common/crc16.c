#include "crc16.h"
#include "uprise_proto.h"

/* One CRC-16/CCITT in the firmware: the generated one of uprise_proto.h (nibble table, two
 * lookups a byte), which the E2E checks use too. The bitwise loop this replaced cost ~85
 * cycles a byte: 23 % of an F100 serial step, which then took 1.15 ms of its 1 ms period
 * (python3 -m hil.bench_emu --boards f100 --links serial --functions 8). */
uint16_t crc16_ccitt_false(const uint8_t *data, size_t len)
{
    return uprise_crc16_ccitt(0xFFFFu, data, (unsigned)len);
}

/* CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout): docs/interfaces.md s.4. */
#ifndef UPRISE_CRC16_H
#define UPRISE_CRC16_H
#include <stddef.h>
#include <stdint.h>

uint16_t crc16_ccitt_false(const uint8_t *data, size_t len);

#endif

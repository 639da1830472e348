/* Consistent Overhead Byte Stuffing: the encoded packet contains no 0x00, which delimits packets. */
#ifndef UPRISE_COBS_H
#define UPRISE_COBS_H
#include <stddef.h>
#include <stdint.h>

/* Worst-case encoded size of n bytes (without the 0x00 delimiter). */
#define COBS_MAX_ENCODED(n) ((n) + ((n) / 254u) + 1u)

/* Encodes src[0..len) into dst (capacity cap). Returns the encoded length, or 0 if it does not fit. */
size_t cobs_encode(const uint8_t *src, size_t len, uint8_t *dst, size_t cap);

/* Decodes src[0..len) (no delimiter) into dst (capacity cap). Returns the decoded length,
 * or -1 if the input is malformed (a 0x00 inside, a code running past the end) or too long. */
int cobs_decode(const uint8_t *src, size_t len, uint8_t *dst, size_t cap);

#endif

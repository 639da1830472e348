/* cobs_encode / cobs_decode: decode never writes past cap and agrees with the reference
 * decoder below (written from the COBS definition); decode(encode(x)) == x for any x, and an
 * encoding never contains 0x00. Sizes up to 1 KiB, so 254-byte blocks are exercised
 * (today's packets are shorter; the code will be reused). */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "cobs.h"

static int ref_decode(const uint8_t *src, size_t len, uint8_t *dst, size_t cap)
{
    size_t i = 0, o = 0;
    while (i < len) {
        unsigned code = src[i++];
        if (code == 0u) return -1;
        for (unsigned j = 1; j < code; j++) {
            if (i >= len || src[i] == 0u || o >= cap) return -1;
            dst[o++] = src[i++];
        }
        if (code != 0xFFu && i < len) { /* a block shorter than 254 ends in a zero, except the last */
            if (o >= cap) return -1;
            dst[o++] = 0u;
        }
    }
    return (int)o;
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static uint8_t a[2048], b[2048], enc[2048];
    if (size < 1 || size > 1024) return 0;
    size_t cap = data[0] == 0xFFu ? 2048u : (size_t)data[0] * 4u;  /* also tiny and exact caps */
    const uint8_t *p = data + 1;
    size_t n = size - 1;
    /* 1: arbitrary bytes as an encoded packet */
    memset(a, 0xA5, sizeof a);
    int got = cobs_decode(p, n, a, cap);
    int want = ref_decode(p, n, b, cap);
    if (got != want) abort();
    if (got > 0 && memcmp(a, b, (size_t)got) != 0) abort();
    for (size_t i = cap; i < sizeof a; i++) {
        if (a[i] != 0xA5u) abort();            /* wrote past cap */
    }
    /* 2: arbitrary bytes as a payload: round trip */
    size_t e = cobs_encode(p, n, enc, sizeof enc);
    if (e == 0u || e > COBS_MAX_ENCODED(n)) abort();
    if (memchr(enc, 0, e) != NULL) abort();
    int back = cobs_decode(enc, e, a, sizeof a);
    if (back != (int)n || memcmp(a, p, n) != 0) abort();
    if (cobs_encode(p, n, enc, COBS_MAX_ENCODED(n) - 1u) != 0u) abort(); /* refuses a short buffer */
    return 0;
}

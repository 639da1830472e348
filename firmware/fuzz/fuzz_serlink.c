/* The serial receive path: bytes -> serlink_rx_byte (delimiting, COBS, CRC-16, record layout)
 * -> app_on_frame, with control ticks between bytes. Differential: the records delivered must
 * be exactly those of the packets a reference deframer (below, from docs/interfaces.md s.4)
 * accepts; every reply obeys the shadow model (shadow.h). */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "crc16.h"
#include "serlink.h"
#include "shadow.h"

static serlink_t g_ser;
static shadow_rec_t want[SHADOW_LOG_MAX];
static size_t n_want;

/* Replies leave as packets again: each must be one delimited, zero-free COBS packet. */
static void sink(const uint8_t *buf, size_t len)
{
    if (len < 4u || len > SERLINK_MAX_WIRE || buf[len - 1u] != 0u || memchr(buf, 0, len - 1u) != NULL) abort();
}

static void forward(uint32_t id, const uint8_t *data, uint8_t len)
{
    if (serlink_queue(&g_ser, (uint16_t)id, data, len) != 0) abort();
}

static void ref_packet(const uint8_t *enc, size_t n)
{
    uint8_t raw[1024];
    size_t i = 0, o = 0;
    if (n == 0u || n > SERLINK_MAX_RAW + 1u) return;   /* longer than the receive buffer: dropped */
    while (i < n) {
        unsigned code = enc[i++];
        for (unsigned j = 1; j < code; j++) {
            if (i >= n) return;
            raw[o++] = enc[i++];
        }
        if (code != 0xFFu && i < n) raw[o++] = 0u;
    }
    if (o < 2u || o - 2u > SERLINK_MAX_PAYLOAD) return;
    size_t plen = o - 2u;
    if ((uint16_t)(raw[plen] | (raw[plen + 1] << 8)) != crc16_ccitt_false(raw, plen)) return;
    size_t k = 0, first = n_want;
    while (k < plen) {
        if (plen - k < 3u || raw[k + 2] > plen - k - 3u) { n_want = first; return; }  /* dropped whole */
        if (n_want < SHADOW_LOG_MAX) {
            want[n_want].id = (uint32_t)(raw[k] | (raw[k + 1] << 8));
            want[n_want].len = raw[k + 2];
            memcpy(want[n_want].data, &raw[k + 3], raw[k + 2]);
            n_want++;
        }
        k += 3u + raw[k + 2];
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static uint8_t pkt[4096];
    size_t pn = 0;
    if (size < 1 || size > 4096) return 0;
    shadow_reset();
    serlink_init(&g_ser, sink);
    shadow_forward = forward;
    n_want = 0;
    unsigned tick_every = (data[0] & 0x3Fu) + 1u;  /* the first byte sets how often time passes */
    for (size_t i = 1; i < size; i++) {
        (void)serlink_rx_byte(&g_ser, data[i]);
        serlink_flush(&g_ser);
        if (data[i] == 0u) {
            ref_packet(pkt, pn);
            pn = 0;
        } else if (pn < sizeof pkt) {
            pkt[pn++] = data[i];
        }
        if (i % tick_every == 0u) shadow_tick();
    }
    if (n_want != shadow_log_len) abort();
    for (size_t i = 0; i < n_want; i++) {
        if (want[i].id != shadow_log[i].id || want[i].len != shadow_log[i].len ||
            memcmp(want[i].data, shadow_log[i].data, want[i].len) != 0) abort();
    }
    return 0;
}

#include "serlink.h"
#include "crc16.h"
#include "../app/app.h"

void serlink_init(serlink_t *s, serlink_write_fn write)
{
    s->rx_len = 0u;
    s->rx_overflow = 0u;
    s->tx_len = 0u;
    s->write = write;
}

/* Checks the whole record layout before delivering anything, so a malformed packet never
 * leaves half a step behind. */
static int records_valid(const uint8_t *p, size_t n)
{
    size_t off = 0u;
    while (off < n) {
        if (n - off < SERLINK_REC_HDR) {
            return 0;
        }
        size_t len = p[off + 2u];
        if (len > n - off - SERLINK_REC_HDR) {
            return 0;
        }
        off += SERLINK_REC_HDR + len;
    }
    return 1;
}

static void packet_end(serlink_t *s)
{
    uint8_t raw[SERLINK_MAX_RAW];
    int n = cobs_decode(s->rx, s->rx_len, raw, sizeof raw);
    if (n < 2) {
        app_on_bad_frame();
        return;
    }
    size_t plen = (size_t)n - 2u;
    uint16_t crc = (uint16_t)((uint16_t)raw[plen] | (uint16_t)((uint16_t)raw[plen + 1u] << 8));
    if (crc != crc16_ccitt_false(raw, plen) || plen > SERLINK_MAX_PAYLOAD || !records_valid(raw, plen)) {
        app_on_bad_frame();
        return;
    }
    size_t off = 0u;
    while (off < plen) { /* bounded: records_valid() proved every step advances inside plen */
        uint16_t id = (uint16_t)((uint16_t)raw[off] | (uint16_t)((uint16_t)raw[off + 1u] << 8));
        uint8_t len = raw[off + 2u];
        app_on_frame(id, &raw[off + SERLINK_REC_HDR], len);
        off += SERLINK_REC_HDR + (size_t)len;
    }
}

int serlink_rx_byte(serlink_t *s, uint8_t b)
{
    if (b == 0u) {
        int ended = 1;
        if (s->rx_overflow != 0u) {
            app_on_bad_frame();
        } else if (s->rx_len > 0u) {
            packet_end(s);
        } else {
            ended = 0; /* empty packet: a resync delimiter, not an error */
        }
        s->rx_len = 0u;
        s->rx_overflow = 0u;
        return ended;
    }
    if (s->rx_overflow == 0u) {
        if (s->rx_len < sizeof s->rx) {
            s->rx[s->rx_len++] = b;
        } else {
            s->rx_overflow = 1u;
        }
    }
    return 0;
}

size_t serlink_encode(const uint8_t *payload, size_t len, uint8_t *out, size_t cap)
{
    uint8_t raw[SERLINK_MAX_RAW];
    if (len > SERLINK_MAX_PAYLOAD) {
        return 0u;
    }
    for (size_t i = 0u; i < len; i++) {
        raw[i] = payload[i];
    }
    uint16_t crc = crc16_ccitt_false(payload, len);
    raw[len] = (uint8_t)(crc & 0xFFu);
    raw[len + 1u] = (uint8_t)(crc >> 8);
    size_t n = cobs_encode(raw, len + 2u, out, cap);
    if (n == 0u || n >= cap) {
        return 0u;
    }
    out[n] = 0u;
    return n + 1u;
}

void serlink_flush(serlink_t *s)
{
    uint8_t wire[SERLINK_MAX_WIRE];
    if (s->tx_len == 0u) {
        return;
    }
    size_t n = serlink_encode(s->tx, s->tx_len, wire, sizeof wire);
    s->tx_len = 0u;
    if (n > 0u && s->write != 0) {
        s->write(wire, n);
    }
}

int serlink_queue(serlink_t *s, uint16_t id, const uint8_t *data, uint8_t len)
{
    size_t need = SERLINK_REC_HDR + (size_t)len;
    if (need > SERLINK_MAX_PAYLOAD) {
        return -1;
    }
    if (s->tx_len + need > SERLINK_MAX_PAYLOAD) {
        serlink_flush(s);
    }
    s->tx[s->tx_len++] = (uint8_t)(id & 0xFFu);
    s->tx[s->tx_len++] = (uint8_t)(id >> 8);
    s->tx[s->tx_len++] = len;
    for (uint8_t i = 0u; i < len; i++) {
        s->tx[s->tx_len++] = data[i];
    }
    return 0;
}

/* Serial link layer (docs/interfaces.md s.4): packet = COBS(payload || crc16 LE) || 0x00,
 * payload = records id (u16 LE) | len (u8) | data[len], at most SERLINK_MAX_PAYLOAD bytes.
 * Used unchanged by the STM32 USART transport and the host port's pty/tty transport. */
#ifndef UPRISE_SERLINK_H
#define UPRISE_SERLINK_H
#include <stddef.h>
#include <stdint.h>
#include "cobs.h"
#include "uprise_proto.h"

#define SERLINK_MAX_PAYLOAD UPRISE_SERIAL_MAX_PAYLOAD  /* codegen/schema/messages.toml [serial] */
#define SERLINK_MAX_RAW (SERLINK_MAX_PAYLOAD + 2u)              /* payload + crc16 */
#define SERLINK_MAX_WIRE (COBS_MAX_ENCODED(SERLINK_MAX_RAW) + 1u) /* + 0x00 delimiter */
#define SERLINK_REC_HDR 3u

typedef void (*serlink_write_fn)(const uint8_t *buf, size_t len);

typedef struct {
    uint8_t rx[COBS_MAX_ENCODED(SERLINK_MAX_RAW)];
    size_t rx_len;
    uint8_t rx_overflow;                 /* dropping bytes until the next delimiter */
    uint8_t tx[SERLINK_MAX_PAYLOAD];     /* records queued for the next packet */
    size_t tx_len;
    serlink_write_fn write;
} serlink_t;

void serlink_init(serlink_t *s, serlink_write_fn write);

/* Feeds one received byte. A complete valid packet is delivered record by record to
 * app_on_frame(); a bad one (CRC, COBS, record layout, too long) calls app_on_bad_frame()
 * once and is dropped whole. Returns 1 when a packet (good or bad) ended with this byte. */
int serlink_rx_byte(serlink_t *s, uint8_t b);

/* Queues one record for the next packet; flushes first if it would not fit. Returns 0,
 * or -1 if the record can never fit in a packet (caller bug, nothing sent). */
int serlink_queue(serlink_t *s, uint16_t id, const uint8_t *data, uint8_t len);

/* Sends the queued records as one packet (no-op when nothing is queued). */
void serlink_flush(serlink_t *s);

/* Encodes a payload into a wire packet with delimiter; returns the length or 0 if too big.
 * Exposed so tests and the flush path share one encoder. */
size_t serlink_encode(const uint8_t *payload, size_t len, uint8_t *out, size_t cap);

#endif

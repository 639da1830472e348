/* bxCAN1 driver: hardware filters for our five request ids into FIFO0, RX interrupt into a
 * frame ring, TX into the three mailboxes. */
#ifndef UPRISE_BXCAN_H
#define UPRISE_BXCAN_H
#include <stdint.h>

typedef struct {
    uint32_t id;
    uint8_t len;
    uint8_t bad; /* extended id or remote frame: not ours */
    uint8_t data[8];
} can_frame_t;

int bxcan_init(uint32_t btr);               /* 1 on success, 0 if the peripheral did not answer */
int bxcan_recv(can_frame_t *f);             /* 1 and a frame, or 0 */
int bxcan_send(uint32_t id, const uint8_t *data, uint8_t len); /* 0, or -1 if no mailbox free */
uint32_t bxcan_take_errors(void);
int bxcan_rx_pending(void);
void CAN1_RX0_IRQHandler(void);

#endif

/* USART1 driver: interrupt RX into a ring buffer, interrupt TX from a ring buffer. */
#ifndef UPRISE_USART_H
#define UPRISE_USART_H
#include <stddef.h>
#include <stdint.h>

void usart_init(uint32_t pclk_hz, uint32_t baud);
int usart_getc(uint8_t *b);                  /* 1 and a byte, or 0 if the RX ring is empty */
void usart_write(const uint8_t *buf, size_t len); /* queues; drops (and counts) on a full ring */
uint32_t usart_take_errors(void);            /* RX overruns + ring overflows since last call */
int usart_rx_pending(void);
void USART1_IRQHandler(void);

#endif

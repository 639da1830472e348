#include "usart.h"
#include "board.h"
#include "periph.h"

#define RING 256u /* power of two; > 4 request packets of ~60 bytes */
#define U BOARD_USART1_BASE

static volatile uint8_t rx_buf[RING];
static volatile uint32_t rx_head, rx_tail; /* head written by the ISR only, tail by main only */
static volatile uint8_t tx_buf[RING];
static volatile uint32_t tx_head, tx_tail; /* head by main, tail by the ISR */
static volatile uint32_t errors;

void usart_init(uint32_t pclk_hz, uint32_t baud)
{
    USART_CR1(U) = 0u;
    USART_CR2(U) = 0u; /* 1 stop bit */
    USART_CR3(U) = 0u; /* no flow control */
    USART_BRR(U) = (pclk_hz + baud / 2u) / baud; /* oversampling 16: BRR = fCK / baud */
    USART_CR1(U) = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_RXNEIE;
    nvic_enable(BOARD_USART1_IRQ, 0x80u);
}

void USART1_IRQHandler(void)
{
    /* Bounded: at most one ring's worth per entry. */
    for (uint32_t n = 0u; n < RING; n++) {
        uint32_t sr = USART_SR(U);
        if ((sr & (USART_SR_RXNE | USART_SR_ORE)) != 0u) {
            uint8_t b = (uint8_t)(USART_DR(U) & 0xFFu); /* SR then DR read also clears ORE */
            if ((sr & USART_SR_ORE) != 0u) {
                errors++;
            }
            uint32_t h = rx_head;
            if (h - rx_tail < RING) {
                rx_buf[h & (RING - 1u)] = b;
                rx_head = h + 1u;
            } else {
                errors++;
            }
        } else if ((sr & USART_SR_TXE) != 0u && (USART_CR1(U) & USART_CR1_TXEIE) != 0u) {
            uint32_t t = tx_tail;
            if (t != tx_head) {
                USART_DR(U) = tx_buf[t & (RING - 1u)];
                tx_tail = t + 1u;
            } else {
                USART_CR1(U) &= ~USART_CR1_TXEIE; /* drained */
                break;
            }
        } else {
            break;
        }
    }
}

int usart_getc(uint8_t *b)
{
    uint32_t t = rx_tail;
    if (t == rx_head) {
        return 0;
    }
    *b = rx_buf[t & (RING - 1u)];
    rx_tail = t + 1u;
    return 1;
}

int usart_rx_pending(void)
{
    return rx_tail != rx_head;
}

void usart_write(const uint8_t *buf, size_t len)
{
    for (size_t i = 0u; i < len; i++) {
        uint32_t h = tx_head;
        if (h - tx_tail >= RING) {
            errors++;
            break;
        }
        tx_buf[h & (RING - 1u)] = buf[i];
        tx_head = h + 1u;
    }
    irq_disable(); /* CR1 is also written by the ISR */
    USART_CR1(U) |= USART_CR1_TXEIE;
    irq_enable();
    /* Pend the interrupt by software as well: QEMU 7.2's USART model raises its IRQ for
     * RXNE only, never for TXE; on silicon this merely starts the first byte early. */
    nvic_pend(BOARD_USART1_IRQ);
}

uint32_t usart_take_errors(void)
{
    irq_disable();
    uint32_t e = errors;
    errors = 0u;
    irq_enable();
    return e;
}

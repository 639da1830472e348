/* STM32F103 clock tree and pins. Registers from RM0008 (rev 21). */
#include "board.h"
#include "cortexm.h"
#include "board_f1.inc"

/* 8 MHz HSE x9 = 72 MHz; flash 2 wait states above 48 MHz + prefetch (RM0008 s.3.3.3);
 * APB1 /2 = 36 MHz (its maximum), APB2 /1 = 72 MHz. */
void board_clock_init(board_clocks_t *c)
{
    f1_clock(c, 9u, 2u | (1u << 4), (4u << 8) | (0u << 11));
}

/* USART1 on PA9/PA10; CAN remapped to PB8 RX / PB9 TX (AFIO_MAPR CAN_REMAP = 10,
 * RM0008 s.9.3.3) because PA11/PA12 carry USB on Blue Pill boards. */
void board_pins_init(void)
{
    RCC_APB2ENR |= RCC_APB2ENR_AFIO | RCC_APB2ENR_IOPA | RCC_APB2ENR_IOPB | RCC_APB2ENR_USART1;
    RCC_APB1ENR |= RCC_APB1ENR_CAN;
    (void)RCC_APB1ENR;
    usart1_pins();
    AFIO_MAPR = (AFIO_MAPR & ~(3u << 13)) | (2u << 13);
    set_crh(GPIOB_BASE, 8u, PIN_IN_PULL);
    GPIO_ODR(GPIOB_BASE) |= (1u << 8);
    set_crh(GPIOB_BASE, 9u, PIN_AF_PP_50MHZ);
}

/* 1 Mbit/s at APB1 = 36 MHz: BRP = 2 -> 18 MHz, 18 tq = 1 + BS1 15 + BS2 2, sample 88.9 %
 * (RM0008 s.24.7.7). */
uint32_t board_can_btr(const board_clocks_t *c)
{
    if (c->pclk1_hz != 36000000u) {
        return 0u;
    }
    return (0u << 24) | ((2u - 1u) << 20) | ((15u - 1u) << 16) | (2u - 1u);
}

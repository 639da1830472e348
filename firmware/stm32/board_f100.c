/* STM32F100 (value line) clock tree and pins. Registers from RM0041 (rev 6). */
#include "board.h"
#include "cortexm.h"
#include "board_f1.inc"

/* 8 MHz HSE x3 = 24 MHz (the part's maximum), APB1 = APB2 = 24 MHz. The value line needs
 * no flash wait states (RM0041 s.3.3.3, FLASH_ACR has no LATENCY field): ACR left at reset. */
void board_clock_init(board_clocks_t *c)
{
    f1_clock(c, 3u, FLASH_ACR, 0u);
}

void board_pins_init(void)
{
    RCC_APB2ENR |= RCC_APB2ENR_AFIO | RCC_APB2ENR_IOPA | RCC_APB2ENR_USART1;
    (void)RCC_APB2ENR;
    usart1_pins();
}

uint32_t board_can_btr(const board_clocks_t *c)
{
    (void)c;
    return 0u; /* no bxCAN on the value line */
}

/* STM32F100RB (Cortex-M3, 24 MHz, value line, 8 KiB RAM; STM32VLDISCOVERY). No CAN on
 * this part: UART only. QEMU: -M stm32vldiscovery. */
#ifndef UPRISE_BOARD_F100_H
#define UPRISE_BOARD_F100_H
#define BOARD_NAME "f100"
#define BOARD_NUM_IRQS 56u          /* RM0041 s.8.1.2 table 53: positions 0..55 */
#define BOARD_SYSCLK_NOMINAL 24000000u
#define BOARD_PCLK1_NOMINAL 24000000u
#define BOARD_PCLK2_NOMINAL 24000000u
#define BOARD_USART1_BASE 0x40013800u /* RM0041 s.2.3 memory map */
#define BOARD_USART1_IRQ 37u
#define BOARD_HAS_CAN 0
#define BOARD_IWDG_PR 0u
#define BOARD_IWDG_RLR 500u          /* LSI ~40 kHz /4 -> ~50 ms */
#endif

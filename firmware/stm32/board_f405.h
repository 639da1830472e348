/* STM32F405 (Cortex-M4F, 168 MHz): the default board. QEMU: -M netduinoplus2. */
#ifndef UPRISE_BOARD_F405_H
#define UPRISE_BOARD_F405_H
#define BOARD_NAME "f405"
#define BOARD_NUM_IRQS 82u          /* RM0090 s.12.2 table 61: positions 0..81 */
#define BOARD_SYSCLK_NOMINAL 168000000u
#define BOARD_PCLK1_NOMINAL 42000000u
#define BOARD_PCLK2_NOMINAL 84000000u
#define BOARD_USART1_BASE 0x40011000u /* RM0090 s.2.3 memory map */
#define BOARD_USART1_IRQ 37u
#define BOARD_HAS_CAN 1
#define BOARD_CAN_RX0_IRQ 20u        /* CAN1_RX0 */
/* IWDG: LSI ~32 kHz (17..47 kHz, datasheet), /4 -> 8 kHz, 400 counts -> ~50 ms (34 ms worst). */
#define BOARD_IWDG_PR 0u
#define BOARD_IWDG_RLR 400u
#endif

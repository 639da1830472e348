/* STM32F103x8 (Cortex-M3, 72 MHz, "Blue Pill"). Not emulated by QEMU (no F103 machine). */
#ifndef UPRISE_BOARD_F103_H
#define UPRISE_BOARD_F103_H
#define BOARD_NAME "f103"
#define BOARD_NUM_IRQS 43u          /* RM0008 s.10.1.2 table 63: positions 0..42 */
#define BOARD_SYSCLK_NOMINAL 72000000u
#define BOARD_PCLK1_NOMINAL 36000000u
#define BOARD_PCLK2_NOMINAL 72000000u
#define BOARD_USART1_BASE 0x40013800u /* RM0008 s.3.3 memory map */
#define BOARD_USART1_IRQ 37u
#define BOARD_HAS_CAN 1
#define BOARD_CAN_RX0_IRQ 20u        /* USB_LP_CAN_RX0 (USB unused) */
/* IWDG: LSI ~40 kHz (30..60 kHz), /4 -> 10 kHz, 500 counts -> ~50 ms (33 ms worst). */
#define BOARD_IWDG_PR 0u
#define BOARD_IWDG_RLR 500u
#endif

/* Peripherals whose register layout is the same on STM32F1 and STM32F4; the base
 * addresses that differ come from the board header. */
#ifndef UPRISE_PERIPH_H
#define UPRISE_PERIPH_H
#include "cortexm.h"

/* USART: RM0090 s.30.6 (F4), RM0008 s.27.6 (F1), RM0041 s.23.6 (F100). */
#define USART_SR(b)  REG32((b) + 0x00u)
#define USART_DR(b)  REG32((b) + 0x04u)
#define USART_BRR(b) REG32((b) + 0x08u)
#define USART_CR1(b) REG32((b) + 0x0Cu)
#define USART_CR2(b) REG32((b) + 0x10u)
#define USART_CR3(b) REG32((b) + 0x14u)
#define USART_SR_ORE  (1u << 3)
#define USART_SR_RXNE (1u << 5)
#define USART_SR_TXE  (1u << 7)
#define USART_CR1_RE     (1u << 2)
#define USART_CR1_TE     (1u << 3)
#define USART_CR1_RXNEIE (1u << 5)
#define USART_CR1_TXEIE  (1u << 7)
#define USART_CR1_UE     (1u << 13)

/* bxCAN: RM0090 s.32.9 (F405 CAN1), RM0008 s.24.9 (F103). Same base on both. */
#define CAN1_BASE 0x40006400u
#define CAN_MCR   REG32(CAN1_BASE + 0x000u)
#define CAN_MSR   REG32(CAN1_BASE + 0x004u)
#define CAN_TSR   REG32(CAN1_BASE + 0x008u)
#define CAN_RF0R  REG32(CAN1_BASE + 0x00Cu)
#define CAN_IER   REG32(CAN1_BASE + 0x014u)
#define CAN_ESR   REG32(CAN1_BASE + 0x018u)
#define CAN_BTR   REG32(CAN1_BASE + 0x01Cu)
#define CAN_TIR(m)  REG32(CAN1_BASE + 0x180u + 0x10u * (m))
#define CAN_TDTR(m) REG32(CAN1_BASE + 0x184u + 0x10u * (m))
#define CAN_TDLR(m) REG32(CAN1_BASE + 0x188u + 0x10u * (m))
#define CAN_TDHR(m) REG32(CAN1_BASE + 0x18Cu + 0x10u * (m))
#define CAN_RI0R  REG32(CAN1_BASE + 0x1B0u)
#define CAN_RDT0R REG32(CAN1_BASE + 0x1B4u)
#define CAN_RDL0R REG32(CAN1_BASE + 0x1B8u)
#define CAN_RDH0R REG32(CAN1_BASE + 0x1BCu)
#define CAN_FMR   REG32(CAN1_BASE + 0x200u)
#define CAN_FM1R  REG32(CAN1_BASE + 0x204u)
#define CAN_FS1R  REG32(CAN1_BASE + 0x20Cu)
#define CAN_FFA1R REG32(CAN1_BASE + 0x214u)
#define CAN_FA1R  REG32(CAN1_BASE + 0x21Cu)
#define CAN_FR1(i) REG32(CAN1_BASE + 0x240u + 8u * (i))
#define CAN_FR2(i) REG32(CAN1_BASE + 0x244u + 8u * (i))
#define CAN_MCR_INRQ  (1u << 0)
#define CAN_MCR_SLEEP (1u << 1)
#define CAN_MCR_TXFP  (1u << 2)
#define CAN_MCR_ABOM  (1u << 6)
#define CAN_MSR_INAK  (1u << 0)
#define CAN_TSR_TME0  (1u << 26)
#define CAN_RF0R_FMP0  (3u << 0)
#define CAN_RF0R_FOVR0 (1u << 4)
#define CAN_RF0R_RFOM0 (1u << 5)
#define CAN_IER_FMPIE0 (1u << 1)
#define CAN_IER_FOVIE0 (1u << 3)
#define CAN_RIR_IDE (1u << 2)
#define CAN_RIR_RTR (1u << 1)
#define CAN_TIR_TXRQ (1u << 0)
#define CAN_FMR_FINIT (1u << 0)

/* IWDG: RM0090 s.21.4, RM0008 s.19.4, RM0041 s.17.4. Same base everywhere. */
#define IWDG_KR  REG32(0x40003000u)
#define IWDG_PR  REG32(0x40003004u)
#define IWDG_RLR REG32(0x40003008u)
#define IWDG_SR  REG32(0x4000300Cu)
#define IWDG_KEY_UNLOCK  0x5555u
#define IWDG_KEY_REFRESH 0xAAAAu
#define IWDG_KEY_START   0xCCCCu

#endif

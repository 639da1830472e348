/* What a board provides to the runtime. Everything that differs between boards (clock
 * tree, pins, base addresses, vector count) is in one board_<name>.{h,c} pair. */
#ifndef UPRISE_BOARD_H
#define UPRISE_BOARD_H
#include <stdint.h>

#if defined(UPRISE_BOARD_F405)
#include "board_f405.h"
#elif defined(UPRISE_BOARD_F103)
#include "board_f103.h"
#elif defined(UPRISE_BOARD_F100)
#include "board_f100.h"
#else
#error "define one of UPRISE_BOARD_F405, UPRISE_BOARD_F103, UPRISE_BOARD_F100"
#endif

#define UART_BAUD 921600u /* 1 kHz steps need ~60 B request + ~25 B reply per ms */

typedef struct {
    uint32_t sysclk_hz; /* core and SysTick clock */
    uint32_t pclk1_hz;  /* APB1: bxCAN */
    uint32_t pclk2_hz;  /* APB2: USART1 */
    uint8_t nominal;    /* 1 if the board's nominal tree (HSE PLL) is running */
    uint8_t emulated;   /* RCC reads all-zero: an emulator without RCC model (QEMU) */
} board_clocks_t;

/* Starts HSE and the PLL with bounded waits; falls back (documented per board) if the
 * crystal does not start. */
void board_clock_init(board_clocks_t *c);

/* Peripheral clocks and pin muxing for USART1 (and CAN1 on boards that have it). */
void board_pins_init(void);

/* 1 if the last reset came from the independent watchdog; clears the reset flags. */
uint8_t board_reset_was_iwdg(void);

/* bxCAN bit timing for 1 Mbit/s at the given APB1 clock, 0 if not reachable. */
uint32_t board_can_btr(const board_clocks_t *c);

#endif

/* STM32 main loop: SysTick ticks, USART1 packets and CAN1 frames into the application. */
#include <stdint.h>
#include "app.h"
#include "board.h"
#include "cortexm.h"
#include "periph.h"
#include "runtime.h"
#include "serlink.h"
#include "uprise_law.h"
#include "uprise_proto.h"
#include "usart.h"
#if BOARD_HAS_CAN
#include "bxcan.h"
#endif

/* Compile-time check that the tick fits SysTick's 24-bit reload at the nominal clock. */
typedef char systick_reload_fits[(BOARD_SYSCLK_NOMINAL / UPRISE_CONTROL_HZ - 1u <= SYST_RVR_MAX) ? 1 : -1];

#define MAX_CATCHUP_TICKS 8u  /* after a long stall, do not spend the loop only on ticks */
#define MAX_RX_BYTES 128u     /* per loop pass, so ticks are never starved by a flood */
#define MAX_RX_FRAMES 16u

volatile uint32_t runtime_ticks_pending;

enum { LINK_UART, LINK_CAN };
static uint8_t active_link = LINK_UART; /* reply on the link the last request came from */
static serlink_t ser;

void SysTick_Handler(void)
{
    runtime_ticks_pending++;
}

void transport_send(uint32_t id, const uint8_t *data, uint8_t len)
{
#if BOARD_HAS_CAN
    if (active_link == LINK_CAN) {
        (void)bxcan_send(id, data, len); /* a full mailbox set shows up as a timeout upstream */
        return;
    }
#endif
    (void)serlink_queue(&ser, (uint16_t)id, data, len);
}

static void iwdg_start(void)
{
    IWDG_KR = IWDG_KEY_START; /* starts the LSI too */
    IWDG_KR = IWDG_KEY_UNLOCK;
    IWDG_PR = BOARD_IWDG_PR;
    IWDG_RLR = BOARD_IWDG_RLR;
    IWDG_KR = IWDG_KEY_REFRESH;
}

static int work_pending(void)
{
    if (runtime_ticks_pending != 0u || usart_rx_pending()) {
        return 1;
    }
#if BOARD_HAS_CAN
    if (bxcan_rx_pending()) {
        return 1;
    }
#endif
    return 0;
}

int main(void)
{
    board_clocks_t clk;
    uint8_t boot_fault = (uint8_t)UPRISE_FAULT_NONE;

    if (board_reset_was_iwdg()) {
        boot_fault = (uint8_t)UPRISE_FAULT_WATCHDOG;
    }
    if (runtime_fault_marker == RUNTIME_FAULT_MAGIC) {
        boot_fault = (uint8_t)UPRISE_FAULT_HARDFAULT;
    }
    runtime_fault_marker = 0u;

    SCB_CCR |= SCB_CCR_DIV_0_TRP;    /* a division by zero is a fault, not a silent 0 */
    SCB_SHCSR |= SCB_SHCSR_FAULTS;   /* separate handlers (all end in Fault_Handler) */

    board_clock_init(&clk);
    board_pins_init();
    usart_init(clk.pclk2_hz, UART_BAUD);
#if BOARD_HAS_CAN
    (void)bxcan_init(board_can_btr(&clk));
#endif
    iwdg_start();
    serlink_init(&ser, usart_write);

    /* SysTick at the same priority as the USART/CAN IRQs: handlers never nest, which keeps
     * the worst stack = main + one handler (codegen/firmware.py stack_report). */
    SCB_SHPR3 = (SCB_SHPR3 & 0x00FFFFFFu) | (0x80u << 24);
    SYST_RVR = clk.sysclk_hz / UPRISE_CONTROL_HZ - 1u;
    SYST_CVR = 0u;
    SYST_CSR = SYST_CSR_CLKSOURCE | SYST_CSR_TICKINT | SYST_CSR_ENABLE;

    app_init(boot_fault);
    serlink_flush(&ser);

    for (;;) {
        IWDG_KR = IWDG_KEY_REFRESH; /* the loop is alive: the law and handlers are bounded */

        irq_disable();
        uint32_t ticks = runtime_ticks_pending;
        runtime_ticks_pending = 0u;
        irq_enable();
        if (ticks > MAX_CATCHUP_TICKS) {
            ticks = MAX_CATCHUP_TICKS;
        }
        for (uint32_t i = 0u; i < ticks; i++) {
            app_on_tick();
        }

        uint32_t errs = usart_take_errors();
#if BOARD_HAS_CAN
        errs += bxcan_take_errors();
#endif
        if (errs != 0u) {
            app_on_bad_frame();
        }

        uint8_t b;
        for (uint32_t n = 0u; n < MAX_RX_BYTES && usart_getc(&b); n++) {
            active_link = LINK_UART;
            if (serlink_rx_byte(&ser, b) != 0) {
                serlink_flush(&ser); /* one reply packet per request packet */
            }
        }
#if BOARD_HAS_CAN
        can_frame_t f;
        for (uint32_t n = 0u; n < MAX_RX_FRAMES && bxcan_recv(&f); n++) {
            active_link = LINK_CAN;
            if (f.bad != 0u) {
                app_on_bad_frame();
            } else {
                app_on_frame(f.id, f.data, f.len);
            }
        }
#endif
        serlink_flush(&ser); /* STATUS from ticks or errors */

        irq_disable();
        if (!work_pending()) {
            cpu_wfi(); /* a pending interrupt wakes WFI even with PRIMASK set */
        }
        irq_enable();
    }
}

/* Vector table, reset handler and fault handlers (ARMv7-M: DDI 0403 B1.5). */
#include <stddef.h>
#include <stdint.h>
#include "board.h"
#include "cortexm.h"
#include "runtime.h"
#include "usart.h"
#if BOARD_HAS_CAN
#include "bxcan.h"
#endif

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;
int main(void);
void Reset_Handler(void);
void Default_Handler(void);
void Fault_Handler(void);
void SysTick_Handler(void);

/* Survives a reset (NOLOAD, not zeroed): tells the next boot that a fault handler ran. */
__attribute__((section(".noinit"))) volatile uint32_t runtime_fault_marker;

typedef void (*vector_t)(void);

#define CORE_VECTORS 16u

__attribute__((section(".isr_vector"), used))
const vector_t vector_table[CORE_VECTORS + BOARD_NUM_IRQS] = {
    [0] = (vector_t)(uintptr_t)&_estack,
    [1] = Reset_Handler,
    [2] = Fault_Handler,  /* NMI */
    [3] = Fault_Handler,  /* HardFault */
    [4] = Fault_Handler,  /* MemManage */
    [5] = Fault_Handler,  /* BusFault */
    [6] = Fault_Handler,  /* UsageFault */
    [11] = Default_Handler, /* SVCall */
    [12] = Default_Handler, /* DebugMonitor */
    [14] = Default_Handler, /* PendSV */
    [15] = SysTick_Handler,
    [CORE_VECTORS + BOARD_USART1_IRQ] = USART1_IRQHandler,
#if BOARD_HAS_CAN
    [CORE_VECTORS + BOARD_CAN_RX0_IRQ] = CAN1_RX0_IRQHandler,
#endif
};

void Reset_Handler(void)
{
#if defined(__ARM_FP)
    SCB_CPACR |= (0xFu << 20); /* CP10/CP11 full access before any FP instruction */
    cpu_dsb_isb();
#endif
    uint32_t *src = &_sidata;
    for (uint32_t *dst = &_sdata; dst < &_edata;) {
        *dst++ = *src++;
    }
    for (uint32_t *dst = &_sbss; dst < &_ebss;) {
        *dst++ = 0u;
    }
    (void)main();
    for (;;) {
        cpu_wfi();
    }
}

/* An interrupt we never enabled: treat as a fault rather than spin silently. */
void Default_Handler(void)
{
    Fault_Handler();
}

/* Any fault: no torque can be trusted any more. Leave a marker and reset; the next boot
 * reports fault HARDFAULT (latched) and zero torque until a reset command. */
void Fault_Handler(void)
{
    irq_disable();
    runtime_fault_marker = RUNTIME_FAULT_MAGIC;
    cpu_dsb_isb();
    SCB_AIRCR = SCB_AIRCR_RESET;
    for (;;) {
        /* wait for the reset */
    }
}

/* The compiler may emit calls to these for struct copies; no C library is linked. */
void *memcpy(void *dst, const void *src, size_t n);
void *memset(void *dst, int c, size_t n);

void *memcpy(void *dst, const void *src, size_t n)
{
    uint8_t *d = dst;
    const uint8_t *s = src;
    for (size_t i = 0u; i < n; i++) {
        d[i] = s[i];
    }
    return dst;
}

void *memset(void *dst, int c, size_t n)
{
    uint8_t *d = dst;
    for (size_t i = 0u; i < n; i++) {
        d[i] = (uint8_t)c;
    }
    return dst;
}

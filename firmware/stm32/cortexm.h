/* Cortex-M3/M4 core registers used by the runtime. These are architectural (ARMv7-M
 * Architecture Reference Manual, DDI 0403, chapter B3), identical on every STM32 part. */
#ifndef UPRISE_CORTEXM_H
#define UPRISE_CORTEXM_H
#include <stdint.h>

#define REG32(addr) (*(volatile uint32_t *)(uintptr_t)(addr))
#define REG8(addr)  (*(volatile uint8_t *)(uintptr_t)(addr))

/* SysTick, B3.3.2 */
#define SYST_CSR REG32(0xE000E010u)
#define SYST_RVR REG32(0xE000E014u)
#define SYST_CVR REG32(0xE000E018u)
#define SYST_CSR_ENABLE    (1u << 0)
#define SYST_CSR_TICKINT   (1u << 1)
#define SYST_CSR_CLKSOURCE (1u << 2) /* processor clock: QEMU models it, and it is exact */
#define SYST_RVR_MAX 0x00FFFFFFu

/* NVIC, B3.4.3 */
#define NVIC_ISER(n) REG32(0xE000E100u + 4u * (n))
#define NVIC_ISPR(n) REG32(0xE000E200u + 4u * (n))
#define NVIC_ICPR(n) REG32(0xE000E280u + 4u * (n))
#define NVIC_IPR8(irq) REG8(0xE000E400u + (irq))

/* System control block, B3.2.2 */
#define SCB_ICSR  REG32(0xE000ED04u)
#define SCB_AIRCR REG32(0xE000ED0Cu)
#define SCB_CCR   REG32(0xE000ED14u)
#define SCB_SHPR3 REG32(0xE000ED20u) /* PendSV [23:16], SysTick [31:24] */
#define SCB_SHCSR REG32(0xE000ED24u)
#define SCB_CFSR  REG32(0xE000ED28u)
#define SCB_CPACR REG32(0xE000ED88u) /* only on parts with an FPU */
#define SCB_AIRCR_RESET (0x05FA0000u | (1u << 2)) /* VECTKEY | SYSRESETREQ */
#define SCB_CCR_DIV_0_TRP (1u << 4)               /* integer /0 traps instead of giving 0 */
#define SCB_SHCSR_FAULTS ((1u << 16) | (1u << 17) | (1u << 18)) /* MemManage, Bus, Usage */

static inline void irq_disable(void) { __asm volatile("cpsid i" ::: "memory"); }
static inline void irq_enable(void) { __asm volatile("cpsie i" ::: "memory"); }
static inline void cpu_wfi(void) { __asm volatile("wfi" ::: "memory"); }
static inline void cpu_dsb_isb(void) { __asm volatile("dsb\n\tisb" ::: "memory"); }

static inline void nvic_enable(uint32_t irq, uint8_t prio)
{
    NVIC_IPR8(irq) = prio;
    NVIC_ICPR(irq >> 5) = 1u << (irq & 31u);
    NVIC_ISER(irq >> 5) = 1u << (irq & 31u);
}

static inline void nvic_pend(uint32_t irq)
{
    NVIC_ISPR(irq >> 5) = 1u << (irq & 31u);
}

#endif

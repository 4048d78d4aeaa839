/* startup.c: reset and exception vectors of the PIL firmware (ARMv7-M), with no C library
 * start-up code: copy .data, zero .bss, paint the stack, turn the FPU on, call main.
 * The symbols come from mps2_an386.ld. */
#include <stdint.h>

#include "board.h"
#include "firmware.h"

extern uint32_t __data_load[], __data_start[], __data_end[], __bss_start[], __bss_end[];
extern uint32_t __stack_limit[], __stack_top[];

int main(void);
void cf_reset_handler(void);
void cf_exception_handler(void);

typedef void (*cf_vector)(void);

/* The ARMv7-M vector table: initial stack pointer, reset, then the 14 system exceptions
 * (NMI, HardFault, MemManage, BusFault, UsageFault, 4 reserved, SVCall, DebugMonitor,
 * reserved, PendSV, SysTick). No peripheral interrupt is enabled. */
__attribute__((section(".vectors"), used)) static const cf_vector cf_vectors[16] = {
    (cf_vector)(uintptr_t)__stack_top, cf_reset_handler, cf_exception_handler, cf_exception_handler,
    cf_exception_handler, cf_exception_handler, cf_exception_handler, 0, 0, 0, 0, cf_exception_handler,
    cf_exception_handler, 0, cf_exception_handler, cf_exception_handler,
};

void cf_reset_handler(void)
{
    uint32_t *dst;
    const uint32_t *src = __data_load;
    for (dst = __data_start; dst < __data_end; ++dst) {
        *dst = *src++;
    }
    for (dst = __bss_start; dst < __bss_end; ++dst) {
        *dst = 0u;
    }
    cf_stack_paint();
    SCB_CPACR |= SCB_CPACR_FPU_FULL;
    __asm volatile("dsb\n\tisb" ::: "memory");
    (void)main();
    for (;;) {
    }
}

void cf_stack_paint(void)
{
    uint32_t *dst;
    uintptr_t sp;
    __asm volatile("mov %0, sp" : "=r"(sp));
    for (dst = __stack_limit; (uintptr_t)dst < sp - CF_STACK_GUARD_BYTES; ++dst) {
        *dst = CF_STACK_PAINT;
    }
}

uint32_t cf_stack_untouched_bytes(void)
{
    const uint32_t *p = __stack_limit;
    while (*p == CF_STACK_PAINT) {
        ++p;
    }
    return (uint32_t)((uintptr_t)p - (uintptr_t)__stack_limit);
}

uint32_t cf_stack_top(void)
{
    return (uint32_t)(uintptr_t)__stack_top;
}

uint32_t cf_stack_limit(void)
{
    return (uint32_t)(uintptr_t)__stack_limit;
}

void cf_exception_handler(void)
{
    uint32_t ipsr;
    __asm volatile("mrs %0, ipsr" : "=r"(ipsr));
    cf_report_exception(ipsr);
    for (;;) {
    }
}

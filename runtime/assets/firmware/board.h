/* board.h: the few peripherals of the MPS2 AN386 (Cortex-M4F) that the PIL firmware uses,
 * at the addresses of the board's manual (Arm AN386) and of QEMU 7.2's mps2-an386 machine. */
#ifndef CF_BOARD_H
#define CF_BOARD_H

#include <stdint.h>

#define CF_REG32(addr) (*(volatile uint32_t *)(addr))

/* CMSDK APB UART0: QEMU connects it to the first -serial (or -chardev ... -serial chardev:ID). */
#define UART0_BASE 0x40004000u
#define UART_DATA CF_REG32(UART0_BASE + 0x00u)
#define UART_STATE CF_REG32(UART0_BASE + 0x04u)
#define UART_CTRL CF_REG32(UART0_BASE + 0x08u)
#define UART_INTSTATUS CF_REG32(UART0_BASE + 0x0Cu)
#define UART_BAUDDIV CF_REG32(UART0_BASE + 0x10u)
#define UART_STATE_TX_FULL 0x1u
#define UART_STATE_RX_FULL 0x2u
#define UART_CTRL_TX_RX_ENABLE 0x3u
#define UART_CTRL_RX_INTERRUPT 0x8u
#define UART_INT_RX 0x2u
#define UART0_RX_IRQ 0u /* the board's interrupt line of UART0's receiver */
#define UART_BAUDDIV_MIN 16u /* the CMSDK UART (and QEMU's model of it) refuses to run below 16 */

/* SysTick (ARMv7-M system timer), clocked from the core clock (CLKSOURCE = 1). Under QEMU's
 * -icount the core clock advances a fixed amount per instruction executed, so its counts
 * are instruction counts (times a constant that the firmware measures at boot). */
#define SYST_CSR CF_REG32(0xE000E010u)
#define SYST_RVR CF_REG32(0xE000E014u)
#define SYST_CVR CF_REG32(0xE000E018u)
#define SYST_CSR_ENABLE_CORECLK 0x5u /* ENABLE | CLKSOURCE, no interrupt */
#define SYST_MASK 0x00FFFFFFu        /* a 24-bit down-counter */

/* NVIC: enable and clear-pending registers of interrupts 0..31. The firmware never takes the
 * interrupt (PRIMASK is set); it only lets a pending one end a WFI, so that the core sleeps
 * while it waits for the host instead of polling the UART (a polling core holds QEMU's
 * device lock and slows the emulator's delivery of every byte). */
#define NVIC_ISER0 CF_REG32(0xE000E100u)
#define NVIC_ICPR0 CF_REG32(0xE000E280u)

/* Coprocessor access control: CP10 and CP11 (the FPU) full access. */
#define SCB_CPACR CF_REG32(0xE000ED88u)
#define SCB_CPACR_FPU_FULL (0xFu << 20)

#endif /* CF_BOARD_H */

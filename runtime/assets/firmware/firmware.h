/* firmware.h: what startup.c and pil_main.c share. */
#ifndef CF_FIRMWARE_H
#define CF_FIRMWARE_H

#include <stdint.h>

#define CF_STACK_PAINT 0xDEADBEEFu /* the word the reset handler paints the stack with */
#define CF_STACK_GUARD_BYTES 32u   /* left unpainted below the painter's own frame */

/* Paint the stack from its limit up to just below the caller's frame. */
void cf_stack_paint(void);

/* Bytes of the stack (from its limit up) that no code has written since reset. */
uint32_t cf_stack_untouched_bytes(void);
uint32_t cf_stack_top(void);
uint32_t cf_stack_limit(void);

/* Called by the exception handler: reports the exception number to the host, then the core halts. */
void cf_report_exception(uint32_t ipsr);

#endif /* CF_FIRMWARE_H */

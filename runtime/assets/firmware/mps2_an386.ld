/* mps2_an386.ld: memory map of the Arm MPS2 board with the AN386 image (Cortex-M4F), as QEMU
 * 7.2's mps2-an386 machine emulates it: code in ZBT SSRAM1 at 0x00000000 (the board's
 * "flash": QEMU loads the ELF there and the core fetches the vector table from address 0),
 * data in ZBT SSRAM2/3 at 0x20000000. The firmware uses a small part of each; the sizes
 * below are the firmware's budget, not the board's 4 MiB banks. No heap: there is no .heap
 * section and no sbrk; the stack is STACK_BYTES at the top of RAM, painted at reset
 * (startup.c) so that its high-water mark can be read. */
STACK_BYTES = 4096;

MEMORY
{
    FLASH (rx) : ORIGIN = 0x00000000, LENGTH = 256K
    RAM (rwx)  : ORIGIN = 0x20000000, LENGTH = 64K
}

ENTRY(cf_reset_handler)

SECTIONS
{
    .text :
    {
        KEEP(*(.vectors))
        *(.text .text.*)
        *(.rodata .rodata.*)
        . = ALIGN(4);
    } > FLASH

    .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > FLASH

    __data_load = LOADADDR(.data);
    .data :
    {
        __data_start = .;
        *(.data .data.*)
        . = ALIGN(4);
        __data_end = .;
    } > RAM AT > FLASH

    .bss (NOLOAD) :
    {
        __bss_start = .;
        *(.bss .bss.* COMMON)
        . = ALIGN(4);
        __bss_end = .;
    } > RAM

    .stack (NOLOAD) :
    {
        . = ALIGN(8);
        __stack_limit = .;
        . += STACK_BYTES;
        . = ALIGN(8);
        __stack_top = .;
    } > RAM

    /DISCARD/ : { *(.heap*) }
}

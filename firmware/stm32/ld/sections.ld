/* Common sections; MEMORY and STACK_SIZE come from the board script that INCLUDEs this. */
ENTRY(Reset_Handler)

SECTIONS
{
    .isr_vector : { KEEP(*(.isr_vector)) } > FLASH

    .text : {
        *(.text .text.*)
        *(.rodata .rodata.*)
        . = ALIGN(4);
    } > FLASH

    .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > FLASH

    _sidata = LOADADDR(.data);
    .data : {
        _sdata = .;
        *(.data .data.*)
        . = ALIGN(4);
        _edata = .;
    } > RAM AT > FLASH

    /* "AT > RAM": QEMU's -kernel zero-fills .bss at its load address (notes/qemu-stm32.md). */
    .bss (NOLOAD) : {
        _sbss = .;
        *(.bss .bss.*)
        *(COMMON)
        . = ALIGN(4);
        _ebss = .;
    } > RAM AT > RAM

    .noinit (NOLOAD) : { *(.noinit .noinit.*) } > RAM

    /* Reserve the stack so that a RAM overflow is a link error, not a field failure. */
    .stack (NOLOAD) : {
        . = ALIGN(8);
        _sstack = .;
        . = . + STACK_SIZE;
    } > RAM
    _estack = ORIGIN(RAM) + LENGTH(RAM);
    ASSERT(_sstack + STACK_SIZE <= _estack, "stack does not fit in RAM")

    /DISCARD/ : { *(.comment) *(.ARM.attributes) }
}

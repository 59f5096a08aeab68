/* Shared sections; a board script defines MEMORY (FLASH, RAM) and includes this. */
ENTRY(Reset_Handler)
STACK_SIZE = 1536;
SECTIONS
{
    .text : { KEEP(*(.vectors)) *(.text*) *(.rodata*) . = ALIGN(4); } > FLASH
    _sidata = LOADADDR(.data);
    .data : { _sdata = .; *(.data*) . = ALIGN(4); _edata = .; } > RAM AT > FLASH
    .bss (NOLOAD) : { _sbss = .; *(.bss*) *(COMMON) . = ALIGN(4); _ebss = .; } > RAM
    _estack = ORIGIN(RAM) + LENGTH(RAM);
    ASSERT(_ebss + STACK_SIZE <= _estack, "RAM budget: .data + .bss + the stack do not fit")
    /DISCARD/ : { *(.ARM.exidx*) *(.comment) }
}

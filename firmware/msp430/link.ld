/* MSP430G2553 linker script for the offline zig/lld build: 16 KB flash at 0xC000, 512 B RAM at
 * 0x0200, vectors at 0xFFE0. clang names an interrupt(N) handler's vector section
 * __interrupt_vector_N (N = byte offset in the table), so section N lands at 0xFFE0 + N. Unused
 * vectors stay erased (0xFFFF); their interrupts are never enabled. */
INCLUDE periph.x

MEMORY {
    ram (wx)  : ORIGIN = 0x0200, LENGTH = 0x0200
    rom (rx)  : ORIGIN = 0xC000, LENGTH = 0x3FE0
    vectors   : ORIGIN = 0xFFE0, LENGTH = 0x0020
}

__stack = ORIGIN(ram) + LENGTH(ram);
ENTRY(_start)

SECTIONS {
    .text : {
        KEEP(*(.text.reset))
        *(.text .text.*)
    } > rom
    .rodata : {
        *(.rodata .rodata.*)
    } > rom
    .data : {
        __data_start = .;
        *(.data .data.*)
        __data_end = .;
    } > ram AT > rom
    __data_load_start = LOADADDR(.data);
    .bss (NOLOAD) : {
        __bss_start = .;
        *(.bss .bss.* COMMON)
        __bss_end = .;
    } > ram
    .vectors : {
        . = 0xFFE0 + 0x00; KEEP(*(__interrupt_vector_0))
        . = 0xFFE0 + 0x02; KEEP(*(__interrupt_vector_2))
        . = 0xFFE0 + 0x04; KEEP(*(__interrupt_vector_4))
        . = 0xFFE0 + 0x06; KEEP(*(__interrupt_vector_6))
        . = 0xFFE0 + 0x08; KEEP(*(__interrupt_vector_8))
        . = 0xFFE0 + 0x0a; KEEP(*(__interrupt_vector_10))
        . = 0xFFE0 + 0x0c; KEEP(*(__interrupt_vector_12))
        . = 0xFFE0 + 0x0e; KEEP(*(__interrupt_vector_14))
        . = 0xFFE0 + 0x10; KEEP(*(__interrupt_vector_16))
        . = 0xFFE0 + 0x12; KEEP(*(__interrupt_vector_18))
        . = 0xFFE0 + 0x14; KEEP(*(__interrupt_vector_20))
        . = 0xFFE0 + 0x16; KEEP(*(__interrupt_vector_22))
        . = 0xFFE0 + 0x18; KEEP(*(__interrupt_vector_24))
        . = 0xFFE0 + 0x1a; KEEP(*(__interrupt_vector_26))
        . = 0xFFE0 + 0x1c; KEEP(*(__interrupt_vector_28))
        . = 0xFFE0 + 0x1e; KEEP(*(__interrupt_vector_30))
        . = 0xFFE0 + 0x20;
    } > vectors =0xFFFF
    /DISCARD/ : {
        *(.eh_frame .eh_frame_hdr .comment .note*)
    }
}

/* Start-up code: stack pointer, .data copy, .bss clear, main; the reset vector; the two C library
 * routines the compiler may emit for struct copies (there is no libc in this build). */
#include <stddef.h>
#include <stdint.h>

extern uint8_t __data_load_start[];
extern uint8_t __data_start[];
extern uint8_t __data_end[];
extern uint8_t __bss_start[];
extern uint8_t __bss_end[];

int main(void);
void polo_c_start(void);

__attribute__((naked, section(".text.reset"))) void _start(void)
{
    __asm__ volatile("mov #__stack, r1\n\tbr #polo_c_start");
}

__attribute__((used, section("__interrupt_vector_30"))) void (*const polo_reset_vector)(void) = _start;

void *memcpy(void *dst, const void *src, size_t n)
{
    uint8_t *d = dst;
    const uint8_t *s = src;

    while (n--) {
        *d++ = *s++;
    }
    return dst;
}

void *memset(void *dst, int value, size_t n)
{
    uint8_t *d = dst;

    while (n--) {
        *d++ = (uint8_t)value;
    }
    return dst;
}

void polo_c_start(void)
{
    uint8_t *src = __data_load_start;
    uint8_t *dst = __data_start;

    /* 0x5A80 = WDTPW | WDTHOLD: the watchdog must not bite during the copy loops. */
    *(volatile uint16_t *)0x0120u = 0x5A80u;
    while (dst < __data_end) {
        *dst++ = *src++;
    }
    for (dst = __bss_start; dst < __bss_end; dst++) {
        *dst = 0;
    }
    main();
    for (;;) {
    }
}

/* The hardware seam of the portable core: one MSP430 implementation (firmware/msp430/hal_msp430.c)
 * and one host implementation (firmware/host/polo_host.c). The core never includes <msp430.h>. */
#ifndef POLO_HAL_H
#define POLO_HAL_H

#include <stdint.h>

struct polo_fw;

/* Drive the switch lines now (port 1 and port 2 output bytes; only the output-mask bits matter). */
void hal_lines_write(struct polo_fw *fw, uint8_t p1, uint8_t p2);
/* Start the slot timer: the first compare fires first_delay_ticks from now, then the ISR writes
 * fw->seq.next_p1/next_p2 and advances its compare by polo_seq_on_compare()'s return value. */
void hal_timer_start(struct polo_fw *fw, uint16_t first_delay_ticks);
void hal_timer_stop(struct polo_fw *fw);
/* Information memory segment holding the persistent defaults. */
void hal_info_read(struct polo_fw *fw, uint8_t *dst, uint8_t n);
uint8_t hal_info_write(struct polo_fw *fw, const uint8_t *src, uint8_t n); /* 0 = ok */
void hal_info_erase(struct polo_fw *fw);

#endif /* POLO_HAL_H */

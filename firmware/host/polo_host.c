/* Host HAL: the portable core on a PC, for the emulated board (loaded with ctypes) and the native
 * tests. A simulated Timer_A in continuous mode counts MCU ticks; the ISR is the same sequence as on
 * the MSP430: write seq.next_p*, advance the compare by seq.next_ticks, call polo_seq_on_compare(). */
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "polo_core.h"
#include "polo_hal.h"
#include "polo_codec.h"

#define INFO_BYTES 64u

struct polo_host {
    struct polo_fw fw; /* first member: the HAL casts fw back to its host */
    uint64_t now_ticks;
    uint64_t next_compare;
    uint8_t timer_on;
    uint8_t p1;
    uint8_t p2;
    uint8_t info[INFO_BYTES];
};

static struct polo_host *host_of(struct polo_fw *fw)
{
    return (struct polo_host *)(void *)fw;
}

void hal_lines_write(struct polo_fw *fw, uint8_t p1, uint8_t p2)
{
    host_of(fw)->p1 = (uint8_t)(p1 & POLO_P1_OUTPUT_MASK);
    host_of(fw)->p2 = (uint8_t)(p2 & POLO_P2_OUTPUT_MASK);
}

void hal_timer_start(struct polo_fw *fw, uint16_t first_delay_ticks)
{
    struct polo_host *h = host_of(fw);

    h->timer_on = 1;
    h->next_compare = h->now_ticks + first_delay_ticks;
}

void hal_timer_stop(struct polo_fw *fw)
{
    host_of(fw)->timer_on = 0;
}

void hal_info_read(struct polo_fw *fw, uint8_t *dst, uint8_t n)
{
    memcpy(dst, host_of(fw)->info, n <= INFO_BYTES ? n : INFO_BYTES);
}

uint8_t hal_info_write(struct polo_fw *fw, const uint8_t *src, uint8_t n)
{
    struct polo_host *h = host_of(fw);

    if (n > INFO_BYTES) {
        return 1;
    }
    memset(h->info, 0xFF, INFO_BYTES);
    memcpy(h->info, src, n);
    return 0;
}

void hal_info_erase(struct polo_fw *fw)
{
    memset(host_of(fw)->info, 0xFF, INFO_BYTES);
}

/* ---- API for Python (ctypes) and the native tests ---- */

size_t polo_host_size(void)
{
    return sizeof(struct polo_host);
}

/* Power-on with erased information memory. */
void polo_host_power_on(struct polo_host *h)
{
    memset(h, 0, sizeof *h);
    memset(h->info, 0xFF, INFO_BYTES);
    polo_init(&h->fw);
}

/* Reset (watchdog, RESET command, reset button): RAM and the timer clear, information memory stays. */
void polo_host_reset(struct polo_host *h)
{
    uint8_t info[INFO_BYTES];

    memcpy(info, h->info, INFO_BYTES);
    memset(h, 0, sizeof *h);
    memcpy(h->info, info, INFO_BYTES);
    polo_init(&h->fw);
}

/* Run the slot timer for `ticks`; records up to `cap` edges (tick, lines, frame position) when the
 * arrays are given. Returns the number of edges, which may exceed cap (the rest are not recorded). */
uint64_t polo_host_advance(struct polo_host *h, uint64_t ticks, size_t cap, uint64_t *t_out,
                           uint8_t *p1_out, uint8_t *p2_out, uint8_t *slot_out)
{
    uint64_t end = h->now_ticks + ticks;
    uint64_t edges = 0;

    while (h->timer_on && h->next_compare <= end) {
        uint8_t slot = h->fw.seq.slot;

        h->now_ticks = h->next_compare;
        hal_lines_write(&h->fw, h->fw.seq.next_p1, h->fw.seq.next_p2);
        if (edges < cap && t_out != NULL) {
            t_out[edges] = h->now_ticks;
            p1_out[edges] = h->p1;
            p2_out[edges] = h->p2;
            slot_out[edges] = slot;
        }
        edges++;
        h->next_compare += h->fw.seq.next_ticks;
        polo_seq_on_compare(&h->fw);
    }
    h->now_ticks = end;
    return edges;
}

/* Bytes from the UART: fed one by one like the main loop does. */
void polo_host_rx(struct polo_host *h, const uint8_t *data, size_t n)
{
    size_t i;

    for (i = 0; i < n; i++) {
        polo_rx_byte(&h->fw, data[i]);
    }
}

/* Drains the pending reply into out; returns the byte count. A requested reset happens once the
 * reply is out, as on the MSP430. */
size_t polo_host_tx(struct polo_host *h, uint8_t *out, size_t cap)
{
    size_t n = 0;
    int16_t byte;

    while (n < cap && (byte = polo_tx_next(&h->fw)) >= 0) {
        out[n++] = (uint8_t)byte;
    }
    if (h->fw.reset_requested && h->fw.tx_len == 0) {
        polo_host_reset(h);
    }
    return n;
}

void polo_host_lines(const struct polo_host *h, uint8_t *p1, uint8_t *p2)
{
    *p1 = h->p1;
    *p2 = h->p2;
}

uint8_t polo_host_mode(const struct polo_host *h)
{
    return h->fw.mode;
}

/* Copy, so the emulated board can run a timeline ahead without disturbing the live board. */
void polo_host_copy(struct polo_host *dst, const struct polo_host *src)
{
    memcpy(dst, src, sizeof *dst);
}

/* Restart the frame at t_0 now (as START does), keeping mode and configuration: the timeline's
 * reference point. Does nothing unless running. */
void polo_host_restart_frame(struct polo_host *h)
{
    if (h->fw.mode == POLO_MODE_RUNNING) {
        polo_seq_start(&h->fw);
    }
}

/* Compiled-in pin tables and codec, for the agreement and test-vector checks. */
uint16_t polo_host_crc16(const uint8_t *data, uint8_t n)
{
    return polo_crc16(data, n);
}

uint8_t polo_host_config_bytes(struct polo_host *h, uint8_t *dst)
{
    return polo_config_write(&polo_run_plan(&h->fw)->cfg, dst);
}

uint64_t polo_host_now(const struct polo_host *h)
{
    return h->now_ticks;
}

uint8_t polo_host_held_state(const struct polo_host *h)
{
    return h->fw.held_state;
}

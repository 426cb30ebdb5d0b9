/* The portable firmware core: TCE slot sequencer (POLO section III-B) and the command protocol.
 * Pure C99, no <msp430.h>: the same sources build for the MSP430G2553 and for the host. */
#ifndef POLO_CORE_H
#define POLO_CORE_H

#include <stdint.h>

#include "polo_pinmap.h"
#include "polo_protocol.h"

#define POLO_CONFIG_BYTES (6u + POLO_MAX_ELEMENTS)
#define POLO_BUF_BYTES (POLO_MAX_DECODED + 1u)
#define POLO_START_DELAY_TICKS 64u
#define POLO_HOLD_ALL_OPEN_OFFSET 1u /* hold state count + 1 = every element open */

struct polo_config {
    uint16_t slot_us;
    uint16_t guard_us;
    uint8_t flags;
    uint8_t count;
    uint8_t order[POLO_MAX_ELEMENTS]; /* element numbers 1..count, a permutation */
};

/* Derived from a configuration by polo_seq_load() (main loop), read by the slot ISR. */
struct polo_timing {
    uint16_t slot_ticks;
    uint16_t guard_ticks;
    uint8_t nslots;    /* count + 1 (+ 1 with the marker slot) */
    uint8_t base_p1;   /* every element shorted */
    uint8_t base_p2;
    uint8_t marker_p1; /* every configured element open */
    uint8_t marker_p2;
};

/* Owned by the slot ISR while running. Describes the NEXT edge: at its compare the ISR writes
 * next_p1/next_p2, advances the compare by next_ticks (how long that state lasts), then calls
 * polo_seq_on_compare() to prepare the edge after it. Updating the compare first keeps it ahead of
 * the timer even when the edges are closer than the ISR is long. */
struct polo_seq {
    uint16_t next_ticks;
    uint8_t slot;     /* frame position of the next edge: 0 = t_0, k = t_order[k-1], count+1 = marker */
    uint8_t in_guard; /* the next edge is the guard edge (all shorted) before slot's state */
    uint8_t next_p1;
    uint8_t next_p2;
};

/* A configuration and its timing: the ISR runs one plan while the main loop prepares the other. */
struct polo_plan {
    struct polo_config cfg;
    struct polo_timing timing;
};

struct polo_fw {
    struct polo_plan plans[2];
    /* Byte offset of the running plan in plans[] (0 or sizeof(struct polo_plan)): an offset, not an
     * index, because the MSP430 has no multiplier and the ISR must not call a multiply routine. */
    volatile uint8_t run_offset;
    volatile uint8_t pending_flag; /* main sets it, the ISR switches plans at the frame boundary */
    struct polo_seq seq;
    volatile uint32_t frame_count;
    uint16_t bad_frames;
    uint8_t mode;
    uint8_t held_state;
    uint8_t status_flags;
    uint8_t last_error;
    uint8_t rx_len;
    uint8_t rx_overflow;
    uint8_t tx_len; /* encoded reply bytes + delimiter still to send; 0 = idle */
    uint8_t tx_pos;
    uint8_t reset_requested;
    uint8_t buf[POLO_BUF_BYTES]; /* received frame, decoded in place, then the reply, encoded in place */
};

#define POLO_PLAN_BYTES ((uint8_t)sizeof(struct polo_plan))

static inline struct polo_plan *polo_run_plan(struct polo_fw *fw)
{
    return (struct polo_plan *)(void *)((uint8_t *)fw->plans + fw->run_offset);
}

static inline struct polo_plan *polo_spare_plan(struct polo_fw *fw)
{
    return (struct polo_plan *)(void *)((uint8_t *)fw->plans + (fw->run_offset ^ POLO_PLAN_BYTES));
}

/* Reset entry: defaults from information memory (checksum) or compiled in, then run the sequence. */
void polo_init(struct polo_fw *fw);
/* One received UART byte (main loop context). */
void polo_rx_byte(struct polo_fw *fw, uint8_t byte);
/* Next reply byte to transmit, or -1 when there is none. */
int16_t polo_tx_next(struct polo_fw *fw);
/* Slot ISR body, after it wrote seq.next_p1/next_p2 and advanced the compare by seq.next_ticks. */
void polo_seq_on_compare(struct polo_fw *fw);

/* Sequencer internals shared by polo_seq.c and polo_proto.c. */
void polo_seq_load(struct polo_plan *plan);
void polo_seq_start(struct polo_fw *fw);
void polo_seq_stop(struct polo_fw *fw);
uint8_t polo_seq_hold(struct polo_fw *fw, uint8_t state);
uint8_t polo_config_parse(const uint8_t *src, uint8_t n, struct polo_config *out);
uint8_t polo_config_write(const struct polo_config *cfg, uint8_t *dst);
void polo_config_defaults(struct polo_config *cfg);

#endif /* POLO_CORE_H */

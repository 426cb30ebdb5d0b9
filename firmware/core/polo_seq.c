/* TCE slot sequencer: t_0 (all shorted), then element order[k] open alone, one slot each, repeating
 * (POLO section III-B). Timing comes from the timer compare; this code only decides the next edge. */
#include "polo_core.h"

#include "polo_hal.h"

static const uint8_t pin_p1[POLO_MAX_ELEMENTS + 1u] = POLO_PIN_TABLES_INIT_P1;
static const uint8_t pin_p2[POLO_MAX_ELEMENTS + 1u] = POLO_PIN_TABLES_INIT_P2;

void polo_config_defaults(struct polo_config *cfg)
{
    uint8_t i;

    cfg->slot_us = POLO_DEFAULT_SLOT_US;
    cfg->guard_us = POLO_DEFAULT_GUARD_US;
    cfg->flags = POLO_DEFAULT_FLAGS;
    cfg->count = POLO_DEFAULT_COUNT;
    for (i = 0; i < POLO_MAX_ELEMENTS; i++) {
        cfg->order[i] = (uint8_t)(i < POLO_DEFAULT_COUNT ? i + 1u : 0u);
    }
}

void polo_seq_load(struct polo_plan *plan)
{
    struct polo_timing *t = &plan->timing;
    const struct polo_config *c = &plan->cfg;
    uint8_t i;

    t->slot_ticks = (uint16_t)(c->slot_us * POLO_TICKS_PER_US);
    t->guard_ticks = (uint16_t)(c->guard_us * POLO_TICKS_PER_US);
    t->nslots = (uint8_t)(c->count + 1u + ((c->flags & POLO_FLAG_MARKER) ? 1u : 0u));
    /* Open-high wiring: shorted lines are low; open-low wiring (BF1101WR gate drive): high. */
    t->base_p1 = (c->flags & POLO_FLAG_OPEN_HIGH) ? 0u : POLO_P1_ELEMENT_MASK;
    t->base_p2 = (c->flags & POLO_FLAG_OPEN_HIGH) ? 0u : POLO_P2_ELEMENT_MASK;
    t->marker_p1 = t->base_p1;
    t->marker_p2 = t->base_p2;
    for (i = 0; i < c->count; i++) {
        t->marker_p1 ^= pin_p1[c->order[i]];
        t->marker_p2 ^= pin_p2[c->order[i]];
    }
}

/* Lines of one frame position (slot 0 raises the frame signal) and how long that state lasts. */
static void slot_edge(struct polo_fw *fw, uint8_t slot)
{
    struct polo_seq *s = &fw->seq;
    const struct polo_plan *plan = polo_run_plan(fw);
    const struct polo_timing *t = &plan->timing;
    const struct polo_config *c = &plan->cfg;
    uint8_t element;

    s->in_guard = 0;
    if (slot == 0) {
        s->next_p1 = (uint8_t)(t->base_p1 | POLO_P1_FRAME_MASK);
        s->next_p2 = t->base_p2;
        s->next_ticks = t->slot_ticks;
        return;
    }
    if (slot > c->count) {
        s->next_p1 = t->marker_p1;
        s->next_p2 = t->marker_p2;
    } else {
        element = c->order[slot - 1u];
        s->next_p1 = (uint8_t)(t->base_p1 ^ pin_p1[element]);
        s->next_p2 = (uint8_t)(t->base_p2 ^ pin_p2[element]);
    }
    s->next_ticks = (uint16_t)(t->slot_ticks - t->guard_ticks);
}

void polo_seq_on_compare(struct polo_fw *fw)
{
    struct polo_seq *s = &fw->seq;
    const struct polo_timing *t;

    if (s->in_guard) {
        slot_edge(fw, s->slot);
        return;
    }
    if (++s->slot == polo_run_plan(fw)->timing.nslots) {
        s->slot = 0;
        fw->frame_count++;
        /* New configurations start on a frame boundary, so every frame is uniform; the main loop
         * prepared the spare buffer and its timing, so the switch is one store. */
        if (fw->pending_flag) {
            fw->run_offset ^= POLO_PLAN_BYTES;
            fw->pending_flag = 0;
        }
    }
    t = &polo_run_plan(fw)->timing;
    if (t->guard_ticks != 0 && s->slot != 0) {
        s->in_guard = 1;
        s->next_p1 = t->base_p1;
        s->next_p2 = t->base_p2;
        s->next_ticks = t->guard_ticks;
    } else {
        slot_edge(fw, s->slot);
    }
}

/* With the timer stopped the ISR cannot race us: a waiting configuration takes effect now. */
static void stop_timer_and_apply(struct polo_fw *fw)
{
    hal_timer_stop(fw);
    if (fw->pending_flag) {
        fw->run_offset ^= POLO_PLAN_BYTES;
        fw->pending_flag = 0;
    }
}

void polo_seq_start(struct polo_fw *fw)
{
    stop_timer_and_apply(fw);
    fw->seq.slot = 0;
    slot_edge(fw, 0);
    fw->mode = POLO_MODE_RUNNING;
    hal_timer_start(fw, POLO_START_DELAY_TICKS);
}

void polo_seq_stop(struct polo_fw *fw)
{
    const struct polo_timing *t;

    stop_timer_and_apply(fw);
    t = &polo_run_plan(fw)->timing;
    fw->mode = POLO_MODE_STOPPED;
    hal_lines_write(fw, t->base_p1, t->base_p2);
}

uint8_t polo_seq_hold(struct polo_fw *fw, uint8_t state)
{
    const struct polo_config *cfg = &(fw->pending_flag ? polo_spare_plan(fw) : polo_run_plan(fw))->cfg;
    const struct polo_timing *t;
    uint8_t p1;
    uint8_t p2;

    if (state > cfg->count + POLO_HOLD_ALL_OPEN_OFFSET) {
        return POLO_ERR_OUT_OF_RANGE;
    }
    stop_timer_and_apply(fw);
    t = &polo_run_plan(fw)->timing;
    p1 = t->base_p1;
    p2 = t->base_p2;
    if (state > cfg->count) {
        p1 = t->marker_p1;
        p2 = t->marker_p2;
    } else if (state != 0) {
        p1 = (uint8_t)(p1 ^ pin_p1[state]);
        p2 = (uint8_t)(p2 ^ pin_p2[state]);
    }
    fw->mode = POLO_MODE_HOLDING;
    fw->held_state = state;
    hal_lines_write(fw, p1, p2);
    return POLO_ERR_OK;
}

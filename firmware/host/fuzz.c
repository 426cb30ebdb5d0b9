/* Native fuzz driver for the frame parser (host build, run under ASan/UBSan by the tests):
 *   polo_fuzz FRAMES SEED
 * Feeds FRAMES generated frames (random bytes, structured frames with good and bad CRCs, mutations
 * of valid commands) and checks after each one: exactly one reply, a valid reply frame, and for every
 * rejected frame (NACK) that configuration, mode, sequencer and lines are unchanged. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "polo_codec.h"
#include "polo_core.h"

struct polo_host;
size_t polo_host_size(void);
void polo_host_power_on(struct polo_host *h);
uint64_t polo_host_advance(struct polo_host *h, uint64_t ticks, size_t cap, uint64_t *t_out,
                           uint8_t *p1_out, uint8_t *p2_out, uint8_t *slot_out);
void polo_host_rx(struct polo_host *h, const uint8_t *data, size_t n);
size_t polo_host_tx(struct polo_host *h, uint8_t *out, size_t cap);
void polo_host_lines(const struct polo_host *h, uint8_t *p1, uint8_t *p2);

struct snapshot {
    struct polo_plan plans[2];
    uint8_t run_offset;
    uint8_t pending_flag;
    struct polo_seq seq;
    uint8_t mode;
    uint8_t held_state;
    uint8_t p1;
    uint8_t p2;
};

static uint64_t rng_state;
static union {
    struct polo_fw fw;
    uint64_t align;
    uint8_t bytes[1024];
} storage;

static uint32_t rnd(void)
{
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return (uint32_t)(rng_state >> 16);
}

static void take(const struct polo_host *h, struct snapshot *s)
{
    const struct polo_fw *fw = (const struct polo_fw *)(const void *)h;

    memset(s, 0, sizeof *s);
    memcpy(s->plans, fw->plans, sizeof s->plans);
    s->run_offset = fw->run_offset;
    s->pending_flag = fw->pending_flag;
    s->seq = fw->seq;
    s->mode = fw->mode;
    s->held_state = fw->held_state;
    polo_host_lines(h, &s->p1, &s->p2);
}

/* A raw request (version, seq, cmd, payload) with its CRC, COBS-encoded, delimiter appended. */
static size_t frame(uint8_t *out, const uint8_t *raw, uint8_t n, int good_crc)
{
    uint8_t tmp[300];
    uint16_t crc = polo_crc16(raw, n);
    uint8_t len;

    memcpy(&tmp[1], raw, n);
    if (!good_crc) {
        crc ^= (uint16_t)(1u + rnd() % 0xFFFFu);
    }
    tmp[1u + n] = (uint8_t)(crc >> 8);
    tmp[2u + n] = (uint8_t)crc;
    len = polo_cobs_encode_shifted(tmp, (uint8_t)(n + 2u));
    memcpy(out, tmp, len);
    out[len] = 0;
    return (size_t)len + 1u;
}

static size_t valid_config(uint8_t *raw)
{
    uint8_t count = (uint8_t)(1u + rnd() % POLO_MAX_ELEMENTS);
    uint16_t slot = (uint16_t)(POLO_SLOT_US_MIN + rnd() % 200u);
    uint16_t room = (uint16_t)(slot - POLO_GUARD_MARGIN_US - POLO_GUARD_US_MIN + 1u);
    uint16_t guard = (uint16_t)(slot >= POLO_GUARD_MARGIN_US + POLO_GUARD_US_MIN && rnd() % 2u
                                    ? POLO_GUARD_US_MIN + rnd() % room
                                    : 0u);
    uint8_t i;

    raw[2] = POLO_CMD_CONFIGURE;
    raw[3] = (uint8_t)slot;
    raw[4] = (uint8_t)(slot >> 8);
    raw[5] = (uint8_t)guard;
    raw[6] = (uint8_t)(guard >> 8);
    raw[7] = (uint8_t)(rnd() % 4u);
    raw[8] = count;
    for (i = 0; i < count; i++) {
        raw[9u + i] = (uint8_t)(i + 1u);
    }
    for (i = count; i > 1; i--) {
        uint8_t j = (uint8_t)(rnd() % i);
        uint8_t t = raw[9u + i - 1u];
        raw[9u + i - 1u] = raw[9u + j];
        raw[9u + j] = t;
    }
    return 9u + count;
}

static size_t generate(uint8_t *out)
{
    uint8_t raw[64];
    uint32_t kind = rnd() % 8u;
    size_t n;
    size_t i;

    if (kind == 0) { /* random bytes, delimiter-terminated */
        n = 1u + rnd() % 60u;
        for (i = 0; i < n; i++) {
            out[i] = (uint8_t)(rnd() % 4u ? 1u + rnd() % 255u : rnd() % 256u);
        }
        out[n] = 0;
        return n + 1u;
    }
    raw[0] = (uint8_t)(rnd() % 16u ? POLO_PROTOCOL_VERSION : rnd() % 256u);
    raw[1] = (uint8_t)rnd();
    if (kind <= 3) { /* a structurally plausible request with random command and payload */
        raw[2] = (uint8_t)(rnd() % 12u);
        n = 3u + rnd() % 24u;
        for (i = 3; i < n; i++) {
            raw[i] = (uint8_t)(rnd() % 3u ? rnd() % 16u : rnd() % 256u);
        }
    } else if (kind == 4) {
        n = valid_config(raw);
        if (rnd() % 2u) { /* one corrupted field */
            raw[3u + rnd() % (n - 3u)] = (uint8_t)rnd();
        }
    } else { /* valid short commands keep the state moving */
        static const uint8_t cmds[] = {POLO_CMD_START, POLO_CMD_STOP, POLO_CMD_HOLD, POLO_CMD_STATUS,
                                       POLO_CMD_VERSION, POLO_CMD_SAVE_DEFAULTS, POLO_CMD_CLEAR_DEFAULTS};
        raw[2] = cmds[rnd() % sizeof cmds];
        n = 3;
        if (raw[2] == POLO_CMD_HOLD) {
            raw[n++] = (uint8_t)(rnd() % (POLO_MAX_ELEMENTS + 4u));
        }
    }
    n = frame(out, raw, (uint8_t)n, rnd() % 8u != 0);
    if (rnd() % 6u == 0) { /* flip a bit of the encoded frame (the delimiter stays) */
        out[rnd() % (n - 1u)] ^= (uint8_t)(1u << (rnd() % 8u));
    }
    return n;
}

int main(int argc, char **argv)
{
    struct polo_host *h;
    unsigned long frames;
    unsigned long k;
    unsigned long accepted = 0;
    unsigned long rejected = 0;
    uint8_t in[512];
    uint8_t out[512];

    if (argc != 3) {
        fprintf(stderr, "usage: polo_fuzz FRAMES SEED\n");
        return 2;
    }
    frames = strtoul(argv[1], NULL, 10);
    rng_state = strtoull(argv[2], NULL, 10) * 0x9E3779B97F4A7C15ull + 1u;
    if (polo_host_size() > sizeof storage) {
        return 2;
    }
    h = (struct polo_host *)(void *)&storage;
    polo_host_power_on(h);
    for (k = 0; k < frames; k++) {
        struct snapshot before;
        struct snapshot after;
        size_t n = generate(in);
        size_t m;
        uint8_t dec;
        size_t i;
        size_t run = 0;
        int frames_in = 0;

        polo_host_advance(h, rnd() % 20000u, 0, NULL, NULL, NULL, NULL);
        take(h, &before);
        polo_host_rx(h, in, n);
        m = polo_host_tx(h, out, sizeof out);
        take(h, &after);
        for (i = 0; i < n; i++) {
            frames_in += in[i] == 0 && run != 0;
            run = in[i] == 0 ? 0u : run + 1u;
        }
        /* Empty frames (lone delimiters) get no reply; bit flips can add delimiters, and a frame
         * arriving while a reply is pending is dropped (half duplex): so exactly one reply. */
        if (frames_in == 0 && m == 0) {
            continue;
        }
        if (m == 0 || out[m - 1u] != 0) {
            fprintf(stderr, "frame %lu: no reply\n", k);
            return 1;
        }
        for (i = 0; i + 1u < m; i++) {
            if (out[i] == 0) {
                fprintf(stderr, "frame %lu: several replies for one frame\n", k);
                return 1;
            }
        }
        dec = polo_cobs_decode(out, (uint8_t)(m - 1u));
        if (dec == POLO_COBS_ERROR || dec < 6u || polo_crc16(out, dec) != 0 ||
            out[0] != POLO_PROTOCOL_VERSION || (out[2] & POLO_REPLY_FLAG) == 0) {
            fprintf(stderr, "frame %lu: malformed reply\n", k);
            return 1;
        }
        if (out[3] != POLO_ERR_OK) {
            rejected++;
            if (memcmp(&before, &after, sizeof before) != 0) {
                fprintf(stderr, "frame %lu: rejected (error %u) but the state changed\n", k, out[3]);
                return 1;
            }
        } else {
            accepted++;
        }
    }
    printf("frames=%lu accepted=%lu rejected=%lu\n", frames, accepted, rejected);
    return 0;
}

/* Command protocol (hw/protocol.toml): COBS frames, CRC-16, version byte, sequence numbers, one
 * ACK/NACK reply per request. A rejected frame never touches the configuration or the sequencer. */
#include "polo_core.h"

#include "polo_codec.h"
#include "polo_hal.h"

#define HDR_REQ 3u  /* version, seq, command */
#define HDR_REP 4u  /* version, seq, command | reply flag, status */
#define CRC_BYTES 2u
#define REPLY_PAYLOAD (1u + HDR_REP) /* reply payload offset in buf (raw reply starts at buf[1]) */
#define DEFAULTS_MAGIC 0xA5u
#define DEFAULTS_BYTES (2u + POLO_CONFIG_BYTES + CRC_BYTES)

uint8_t polo_config_parse(const uint8_t *src, uint8_t n, struct polo_config *out)
{
    struct polo_config c;
    uint16_t seen = 0;
    uint8_t i;

    if (n < 6u) {
        return POLO_ERR_BAD_LENGTH;
    }
    c.slot_us = (uint16_t)(src[0] | ((uint16_t)src[1] << 8));
    c.guard_us = (uint16_t)(src[2] | ((uint16_t)src[3] << 8));
    c.flags = src[4];
    c.count = src[5];
    if (c.count < POLO_COUNT_MIN || c.count > POLO_MAX_ELEMENTS) {
        return POLO_ERR_OUT_OF_RANGE;
    }
    if (n != 6u + c.count) {
        return POLO_ERR_BAD_LENGTH;
    }
    if (c.slot_us < POLO_SLOT_US_MIN || c.slot_us > POLO_SLOT_US_MAX || c.guard_us > POLO_GUARD_US_MAX ||
        (c.guard_us != 0 && c.guard_us < POLO_GUARD_US_MIN) ||
        (uint32_t)c.guard_us + POLO_GUARD_MARGIN_US > c.slot_us ||
        (c.flags & (uint8_t)~(POLO_FLAG_OPEN_HIGH | POLO_FLAG_MARKER)) != 0) {
        return POLO_ERR_OUT_OF_RANGE;
    }
    for (i = 0; i < POLO_MAX_ELEMENTS; i++) {
        c.order[i] = 0;
    }
    for (i = 0; i < c.count; i++) {
        uint8_t e = src[6u + i];
        if (e < 1u || e > c.count || (seen & (uint16_t)(1u << e)) != 0) {
            return POLO_ERR_OUT_OF_RANGE;
        }
        seen |= (uint16_t)(1u << e);
        c.order[i] = e;
    }
    *out = c;
    return POLO_ERR_OK;
}

uint8_t polo_config_write(const struct polo_config *cfg, uint8_t *dst)
{
    uint8_t i;

    dst[0] = (uint8_t)cfg->slot_us;
    dst[1] = (uint8_t)(cfg->slot_us >> 8);
    dst[2] = (uint8_t)cfg->guard_us;
    dst[3] = (uint8_t)(cfg->guard_us >> 8);
    dst[4] = cfg->flags;
    dst[5] = cfg->count;
    for (i = 0; i < cfg->count; i++) {
        dst[6u + i] = cfg->order[i];
    }
    return (uint8_t)(6u + cfg->count);
}

static uint8_t defaults_load(struct polo_fw *fw, struct polo_config *cfg)
{
    uint8_t rec[DEFAULTS_BYTES];
    uint8_t n;

    hal_info_read(fw, rec, DEFAULTS_BYTES);
    n = rec[1];
    if (rec[0] != DEFAULTS_MAGIC || n > POLO_CONFIG_BYTES || polo_crc16(rec, (uint8_t)(2u + n + CRC_BYTES)) != 0) {
        return 0;
    }
    return polo_config_parse(&rec[2], n, cfg) == POLO_ERR_OK;
}

static uint8_t defaults_save(struct polo_fw *fw)
{
    uint8_t rec[DEFAULTS_BYTES];
    struct polo_config check;
    uint8_t n;
    uint16_t crc;

    rec[0] = DEFAULTS_MAGIC;
    n = polo_config_write(&polo_run_plan(fw)->cfg, &rec[2]);
    rec[1] = n;
    crc = polo_crc16(rec, (uint8_t)(2u + n));
    rec[2u + n] = (uint8_t)(crc >> 8);
    rec[3u + n] = (uint8_t)crc;
    if (hal_info_write(fw, rec, (uint8_t)(4u + n)) != 0 || !defaults_load(fw, &check)) {
        return POLO_ERR_FLASH;
    }
    return POLO_ERR_OK;
}

void polo_init(struct polo_fw *fw)
{
    fw->pending_flag = 0;
    fw->frame_count = 0;
    fw->bad_frames = 0;
    fw->last_error = 0;
    fw->rx_len = 0;
    fw->rx_overflow = 0;
    fw->tx_len = 0;
    fw->tx_pos = 0;
    fw->reset_requested = 0;
    fw->held_state = 0;
    fw->status_flags = 0;
    fw->run_offset = 0;
    if (defaults_load(fw, &fw->plans[0].cfg)) {
        fw->status_flags = POLO_SF_DEFAULTS_FROM_FLASH;
    } else {
        polo_config_defaults(&fw->plans[0].cfg);
    }
    polo_seq_load(&fw->plans[0]);
    polo_seq_start(fw);
}

static void put_u32(uint8_t *dst, uint32_t v)
{
    dst[0] = (uint8_t)v;
    dst[1] = (uint8_t)(v >> 8);
    dst[2] = (uint8_t)(v >> 16);
    dst[3] = (uint8_t)(v >> 24);
}

static void reply(struct polo_fw *fw, uint8_t seq, uint8_t cmd, uint8_t status, uint8_t payload_len)
{
    uint8_t *raw = &fw->buf[1];
    uint8_t n = (uint8_t)(HDR_REP + payload_len);
    uint16_t crc;

    raw[0] = POLO_PROTOCOL_VERSION;
    raw[1] = seq;
    raw[2] = (uint8_t)(cmd | POLO_REPLY_FLAG);
    raw[3] = status;
    crc = polo_crc16(raw, n);
    raw[n] = (uint8_t)(crc >> 8);
    raw[n + 1u] = (uint8_t)crc;
    fw->tx_len = (uint8_t)(polo_cobs_encode_shifted(fw->buf, (uint8_t)(n + CRC_BYTES)) + 1u);
    fw->tx_pos = 0;
    if (status != POLO_ERR_OK) {
        fw->last_error = status;
        if (fw->bad_frames != 0xFFFFu) {
            fw->bad_frames++;
        }
    }
}

static uint8_t cmd_version(struct polo_fw *fw)
{
    uint8_t *p = &fw->buf[REPLY_PAYLOAD];

    p[0] = POLO_MAGIC_0;
    p[1] = POLO_MAGIC_1;
    p[2] = POLO_MAGIC_2;
    p[3] = POLO_MAGIC_3;
    p[4] = POLO_PROTOCOL_VERSION;
    p[5] = POLO_FIRMWARE_MAJOR;
    p[6] = POLO_FIRMWARE_MINOR;
    put_u32(&p[7], POLO_DEFINITION_HASH);
    p[11] = POLO_MAX_ELEMENTS;
    return 12u;
}

static uint8_t cmd_status(struct polo_fw *fw)
{
    uint8_t *p = &fw->buf[REPLY_PAYLOAD];
    uint32_t frames;
    uint8_t flags = fw->status_flags;
    /* Only main sets pending_flag, so a clear flag means the running plan stays while we read it. */
    const struct polo_config *cfg = &polo_run_plan(fw)->cfg;

    do {
        frames = fw->frame_count;
    } while (frames != fw->frame_count);
    if (fw->pending_flag) {
        cfg = &polo_spare_plan(fw)->cfg;
        flags |= POLO_SF_PENDING;
    }
    p[0] = fw->mode;
    p[1] = fw->held_state;
    put_u32(&p[2], frames);
    p[6] = (uint8_t)fw->bad_frames;
    p[7] = (uint8_t)(fw->bad_frames >> 8);
    p[8] = fw->last_error;
    p[9] = flags;
    return (uint8_t)(10u + polo_config_write(cfg, &p[10]));
}

static uint8_t cmd_configure(struct polo_fw *fw, const uint8_t *payload, uint8_t n)
{
    struct polo_config c;
    uint8_t err;

    if (fw->pending_flag) {
        return POLO_ERR_BUSY;
    }
    err = polo_config_parse(payload, n, &c);
    if (err != POLO_ERR_OK) {
        return err;
    }
    if (fw->mode == POLO_MODE_HOLDING && fw->held_state > c.count + POLO_HOLD_ALL_OPEN_OFFSET) {
        return POLO_ERR_BAD_STATE;
    }
    /* The ISR never reads the spare buffer: fill it and its timing here, outside the ISR. */
    polo_spare_plan(fw)->cfg = c;
    polo_seq_load(polo_spare_plan(fw));
    fw->pending_flag = 1;
    if (fw->mode != POLO_MODE_RUNNING) {
        if (fw->mode == POLO_MODE_HOLDING) {
            polo_seq_hold(fw, fw->held_state);
        } else {
            polo_seq_stop(fw);
        }
    }
    return POLO_ERR_OK;
}

/* Runs a decoded, CRC-checked request; returns the reply status, payload already in place. */
static uint8_t dispatch(struct polo_fw *fw, uint8_t cmd, const uint8_t *payload, uint8_t n, uint8_t *out_len)
{
    uint8_t err = POLO_ERR_OK;

    *out_len = 0;
    switch (cmd) {
    case POLO_CMD_VERSION:
        if (n != 0) {
            return POLO_ERR_BAD_LENGTH;
        }
        *out_len = cmd_version(fw);
        return POLO_ERR_OK;
    case POLO_CMD_STATUS:
        if (n != 0) {
            return POLO_ERR_BAD_LENGTH;
        }
        *out_len = cmd_status(fw);
        return POLO_ERR_OK;
    case POLO_CMD_CONFIGURE:
        err = cmd_configure(fw, payload, n);
        break;
    case POLO_CMD_START:
    case POLO_CMD_STOP:
        if (n != 0) {
            return POLO_ERR_BAD_LENGTH;
        }
        if (cmd == POLO_CMD_START) {
            polo_seq_start(fw);
        } else {
            polo_seq_stop(fw);
        }
        break;
    case POLO_CMD_HOLD:
        if (n != 1) {
            return POLO_ERR_BAD_LENGTH;
        }
        err = polo_seq_hold(fw, payload[0]);
        break;
    case POLO_CMD_SAVE_DEFAULTS:
    case POLO_CMD_CLEAR_DEFAULTS:
        if (n != 0) {
            return POLO_ERR_BAD_LENGTH;
        }
        /* Flash erase halts the CPU for ~12 ms: never while the slot timer runs. */
        if (fw->mode == POLO_MODE_RUNNING) {
            return POLO_ERR_BAD_STATE;
        }
        if (cmd == POLO_CMD_SAVE_DEFAULTS) {
            return defaults_save(fw);
        }
        hal_info_erase(fw);
        return POLO_ERR_OK;
    case POLO_CMD_RESET:
        if (n != 0) {
            return POLO_ERR_BAD_LENGTH;
        }
        fw->reset_requested = 1;
        return POLO_ERR_OK;
    default:
        return POLO_ERR_UNKNOWN_COMMAND;
    }
    if (err == POLO_ERR_OK) {
        fw->status_flags |= POLO_SF_HOST_CONFIGURED;
    }
    return err;
}

static void handle_frame(struct polo_fw *fw)
{
    uint8_t n;
    uint8_t seq;
    uint8_t cmd;
    uint8_t status;
    uint8_t out_len = 0;

    n = fw->rx_overflow ? POLO_COBS_ERROR : polo_cobs_decode(fw->buf, fw->rx_len);
    if (n == POLO_COBS_ERROR || n < HDR_REQ + CRC_BYTES) {
        reply(fw, 0, 0, POLO_ERR_BAD_FRAME, 0);
        return;
    }
    if (polo_crc16(fw->buf, n) != 0) {
        reply(fw, 0, 0, POLO_ERR_BAD_CRC, 0);
        return;
    }
    seq = fw->buf[1];
    cmd = fw->buf[2];
    /* VERSION is answered whatever version the host speaks, so it can tell the user what to flash. */
    if (fw->buf[0] != POLO_PROTOCOL_VERSION && cmd != POLO_CMD_VERSION) {
        status = POLO_ERR_BAD_VERSION;
    } else {
        status = dispatch(fw, cmd, &fw->buf[HDR_REQ], (uint8_t)(n - HDR_REQ - CRC_BYTES), &out_len);
    }
    reply(fw, seq, cmd, status, status == POLO_ERR_OK ? out_len : 0u);
}

void polo_rx_byte(struct polo_fw *fw, uint8_t byte)
{
    if (fw->tx_len != 0) {
        /* Half duplex: a request sent over our reply is lost; the host times out and retries. */
        return;
    }
    if (byte != 0) {
        if (fw->rx_len < POLO_BUF_BYTES) {
            fw->buf[fw->rx_len++] = byte;
        } else {
            fw->rx_overflow = 1;
        }
        return;
    }
    if (fw->rx_len != 0 || fw->rx_overflow) {
        handle_frame(fw);
    }
    fw->rx_len = 0;
    fw->rx_overflow = 0;
}

int16_t polo_tx_next(struct polo_fw *fw)
{
    uint8_t byte;

    if (fw->tx_len == 0) {
        return -1;
    }
    byte = (fw->tx_pos + 1u == fw->tx_len) ? 0u : fw->buf[fw->tx_pos];
    if (++fw->tx_pos == fw->tx_len) {
        fw->tx_len = 0;
        fw->tx_pos = 0;
    }
    return byte;
}

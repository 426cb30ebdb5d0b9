#include "polo_codec.h"

#include "polo_protocol.h"

uint16_t polo_crc16(const uint8_t *data, uint8_t n)
{
    uint16_t crc = POLO_CRC_INIT;
    uint8_t bit;

    while (n--) {
        crc ^= (uint16_t)((uint16_t)*data++ << 8);
        for (bit = 0; bit < 8; bit++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ POLO_CRC_POLY) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

uint8_t polo_cobs_decode(uint8_t *buf, uint8_t n)
{
    uint8_t in = 0;
    uint8_t out = 0;

    while (in < n) {
        uint8_t code = buf[in];
        uint8_t k;

        /* A zero inside a frame or a block running past the end is a framing error. */
        if (code == 0 || (uint16_t)in + code > n) {
            return POLO_COBS_ERROR;
        }
        in++;
        for (k = 1; k < code; k++) {
            if (buf[in] == 0) {
                return POLO_COBS_ERROR;
            }
            buf[out++] = buf[in++];
        }
        if (code != 0xFFu && in < n) {
            buf[out++] = 0;
        }
    }
    return out;
}

uint8_t polo_cobs_encode_shifted(uint8_t *buf, uint8_t n)
{
    /* With the raw bytes one place to the right, every zero (and the placeholder at 0) becomes the
     * distance to the next zero, walking backwards: COBS without a second buffer. */
    uint8_t next = (uint8_t)(n + 1u);
    uint8_t i = (uint8_t)(n + 1u);

    buf[0] = 0;
    do {
        i--;
        if (buf[i] == 0) {
            buf[i] = (uint8_t)(next - i);
            next = i;
        }
    } while (i != 0);
    return (uint8_t)(n + 1u);
}

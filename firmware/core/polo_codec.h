/* Frame codec: CRC-16/CCITT-FALSE and COBS, in place, no allocation. */
#ifndef POLO_CODEC_H
#define POLO_CODEC_H

#include <stdint.h>

#define POLO_COBS_ERROR 0xFFu

uint16_t polo_crc16(const uint8_t *data, uint8_t n);
/* Decode n COBS bytes (no delimiter) in place; returns the decoded length or POLO_COBS_ERROR. */
uint8_t polo_cobs_decode(uint8_t *buf, uint8_t n);
/* Encode the n raw bytes at buf[1..n] in place into buf[0..n]; returns n + 1. Needs n < 254. */
uint8_t polo_cobs_encode_shifted(uint8_t *buf, uint8_t n);

#endif /* POLO_CODEC_H */

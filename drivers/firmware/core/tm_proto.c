/* Framing of drivers/PROTOCOL.md section 1: COBS, CRC-16/CCITT-FALSE, header checks. */
#include "tm_proto.h"

uint16_t tm_crc16(const uint8_t *data, size_t n)
{
    /* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, MSB first, no final xor.  Byte-wise
     * without a table: with x = top byte ^ data folded by its high nibble, the eight shift
     * steps of the polynomial x^16 + x^12 + x^5 + 1 reduce to three shifted copies of x. */
    uint16_t crc = 0xFFFFu;
    for (size_t i = 0; i < n; i++) {
        uint8_t x = (uint8_t)((crc >> 8) ^ data[i]);
        x = (uint8_t)(x ^ (x >> 4));
        crc = (uint16_t)((crc << 8) ^ ((uint16_t)x << 12) ^ ((uint16_t)x << 5) ^ x);
    }
    return crc;
}

size_t tm_cobs_encode(const uint8_t *in, size_t n, uint8_t *out)
{
    size_t code_at = 0, o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFF) {          /* a full block of 254 non-zero bytes */
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return o;
}

int tm_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap)
{
    size_t i = 0, o = 0;
    while (i < n) {
        uint8_t code = in[i];
        if (code == 0)
            return -1;
        size_t end = i + code;
        if (end > n)
            return -1;                      /* block overruns the frame */
        for (size_t j = i + 1; j < end; j++) {
            if (in[j] == 0 || o >= cap)
                return -1;
            out[o++] = in[j];
        }
        i = end;
        if (code != 0xFF && i < n) {        /* the implicit zero, except after the last block */
            if (o >= cap)
                return -1;
            out[o++] = 0;
        }
    }
    return (int)o;
}

int tm_payload_len(uint8_t type)
{
    switch (type) {
    case TM_SETPOINT: return TM_PL_SETPOINT;
    case TM_COMMAND: return TM_PL_COMMAND;
    case TM_HEARTBEAT: return TM_PL_HEARTBEAT;
    case TM_TELEMETRY: return TM_PL_TELEMETRY;
    case TM_ACK: return TM_PL_ACK;
    case TM_NAK: return TM_PL_NAK;
    default: return -1;
    }
}

/* pad bytes of each payload (offset, count); all must be zero */
static int pads_zero(uint8_t type, const uint8_t *pl)
{
    switch (type) {
    case TM_COMMAND: return (pl[1] | pl[2] | pl[3]) == 0;
    case TM_TELEMETRY: return (pl[1] | pl[66] | pl[67]) == 0;
    case TM_ACK: return (pl[5] | pl[6] | pl[7]) == 0;
    case TM_NAK: return (pl[6] | pl[7]) == 0;
    default: return 1;
    }
}

tm_reason tm_decode(const uint8_t *cobs, size_t n, uint8_t *scratch, tm_dir dir, tm_frame *fr)
{
    if (n > TM_MAX_FRAME)
        return TM_REJ_OVERLONG;
    int m = tm_cobs_decode(cobs, n, scratch, TM_MAX_FRAME);
    if (m < 0)
        return TM_REJ_COBS;
    if ((size_t)m < TM_HEADER_LEN + TM_CRC_LEN)
        return TM_REJ_LENGTH;
    size_t body = (size_t)m - TM_CRC_LEN;
    uint16_t crc = (uint16_t)(scratch[body] << 8 | scratch[body + 1]);
    if (tm_crc16(scratch, body) != crc)
        return TM_REJ_CRC;
    if (scratch[0] != TM_VERSION)
        return TM_REJ_VERSION;
    uint8_t type = scratch[1];
    int want = tm_payload_len(type);
    if (want < 0 || (dir == TM_DIR_TO_CONTROLLER && type >= 0x80) || (dir == TM_DIR_TO_HOST && type < 0x80))
        return TM_REJ_TYPE;
    if (body - TM_HEADER_LEN != (size_t)want)
        return TM_REJ_LENGTH;
    if (scratch[3] != 0 || (scratch[2] & (uint8_t)~TM_FLAG_SEQ_RESET) != 0 ||
        !pads_zero(type, scratch + TM_HEADER_LEN))
        return TM_REJ_RESERVED;
    fr->version = scratch[0];
    fr->type = type;
    fr->flags = scratch[2];
    fr->reserved = scratch[3];
    fr->seq = tm_get_u32(scratch + 4);
    fr->timestamp_us = tm_get_u32(scratch + 8);
    fr->payload = scratch + TM_HEADER_LEN;
    fr->payload_len = (uint8_t)want;
    return TM_OK;
}

size_t tm_encode(uint8_t type, uint8_t flags, uint32_t seq, uint32_t timestamp_us,
                 const uint8_t *payload, size_t plen, uint8_t *out)
{
    uint8_t body[TM_MAX_BODY + TM_CRC_LEN];
    if (plen > TM_MAX_BODY - TM_HEADER_LEN)
        return 0;
    body[0] = TM_VERSION;
    body[1] = type;
    body[2] = flags;
    body[3] = 0;
    tm_put_u32(body + 4, seq);
    tm_put_u32(body + 8, timestamp_us);
    for (size_t i = 0; i < plen; i++)
        body[TM_HEADER_LEN + i] = payload[i];
    size_t n = TM_HEADER_LEN + plen;
    uint16_t crc = tm_crc16(body, n);
    body[n] = (uint8_t)(crc >> 8);
    body[n + 1] = (uint8_t)crc;
    size_t m = tm_cobs_encode(body, n + TM_CRC_LEN, out);
    out[m] = 0;
    return m + 1;
}

/* tiltmpc serial protocol, version 2 (drivers/PROTOCOL.md): framing, CRC, message layout.
 *
 * Pure functions over bytes, C99, no allocation, no floating point.  All multi-byte
 * integers on the wire are little-endian except the CRC (big-endian, last two bytes).
 * Header: version u8 | type u8 | flags u8 | reserved u8 | seq u32 | timestamp_us u32 | nonce u32;
 * version 1 (no nonce, 12 bytes) is only decoded far enough to NAK it, and encoded for that NAK.
 */
#ifndef TM_PROTO_H
#define TM_PROTO_H

#include <stddef.h>
#include <stdint.h>

#define TM_VERSION      2u
#define TM_HEADER_LEN   16u
#define TM_HEADER_V1_LEN 12u                 /* the shortest header of any version */
#define TM_CRC_LEN      2u
#define TM_MAX_BODY     (TM_HEADER_LEN + 68u) /* the longest body: a TELEMETRY */
/* longest COBS frame without its delimiter (drivers/protocol.py MAX_FRAME: 87), and with it */
#define TM_MAX_FRAME    (TM_MAX_BODY + TM_CRC_LEN + 1u)
#define TM_MAX_WIRE     (TM_MAX_FRAME + 1u)

/* message types: host -> controller below 0x80, controller -> host from 0x80 */
#define TM_SETPOINT     0x01u
#define TM_COMMAND      0x02u
#define TM_HEARTBEAT    0x03u
#define TM_TELEMETRY    0x81u
#define TM_ACK          0x82u
#define TM_NAK          0x83u

#define TM_PL_SETPOINT  56u
#define TM_PL_COMMAND   4u
#define TM_PL_HEARTBEAT 0u
#define TM_PL_TELEMETRY 68u
#define TM_PL_ACK       8u
#define TM_PL_NAK       8u

#define TM_FLAG_SEQ_RESET 0x01u

enum { TM_CMD_ENABLE = 1, TM_CMD_DISABLE, TM_CMD_HOME, TM_CMD_PARK, TM_CMD_CLEAR_FAULT, TM_CMD_ESTOP };
enum { TM_BOOT = 0, TM_IDLE, TM_HOMING, TM_READY, TM_RUNNING, TM_FAULT, TM_ESTOP_STATE, TM_PARKING };
enum { TM_NAK_BAD_STATE = 1, TM_NAK_OUT_OF_STROKE, TM_NAK_OVERSPEED, TM_NAK_BAD_VALUE, TM_NAK_UNKNOWN,
       TM_NAK_VERSION };

#define TM_F_WATCHDOG  0x01u
#define TM_F_ENDSTOP   0x02u
#define TM_F_TRACKING  0x04u
#define TM_F_SETPOINT  0x08u
#define TM_F_COMMS     0x10u
#define TM_F_DRIVE     0x20u
#define TM_F_ESTOP     0x40u

/* rejection reasons (drivers/protocol.py REJECT_REASONS + ADMIT_REASONS; reserved: a reserved
 * header byte, an undefined flag bit or a pad byte is not zero; direction: a type of the
 * receiver's own direction, e.g. its own frames echoed by the line; nonce: not the current
 * session nonce) */
typedef enum {
    TM_OK = 0, TM_REJ_COBS, TM_REJ_LENGTH, TM_REJ_CRC, TM_REJ_VERSION, TM_REJ_TYPE,
    TM_REJ_OVERLONG, TM_REJ_RESERVED, TM_REJ_DIRECTION, TM_REJ_NONCE, TM_REJ_REPLAY, TM_REJ_COUNT
} tm_reason;

/* which message types a receiver accepts */
typedef enum { TM_DIR_ANY = 0, TM_DIR_TO_CONTROLLER, TM_DIR_TO_HOST } tm_dir;

typedef struct {
    uint8_t version, type, flags, reserved;
    uint32_t seq, timestamp_us, nonce;
    const uint8_t *payload;      /* points into the caller's scratch buffer */
    uint8_t payload_len;
} tm_frame;

uint16_t tm_crc16(const uint8_t *data, size_t n);
/* COBS: out holds at least n + n / 254 + 1 bytes; returns the encoded length (no delimiter) */
size_t tm_cobs_encode(const uint8_t *in, size_t n, uint8_t *out);
/* returns the decoded length, or -1 if malformed or longer than cap */
int tm_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap);

/* payload length of a known type, or -1 */
int tm_payload_len(uint8_t type);
/* Decode one frame (COBS bytes without the delimiter) into fr; scratch holds TM_MAX_FRAME
 * bytes.  Checks in PROTOCOL.md's order: overlong, cobs, length, crc, version, header length,
 * reserved header byte / flags, unknown type, payload length, pad bytes; then the direction
 * (dir).  On a version rejection fr holds the common header fields (version, type, seq) of the
 * authentic frame, for a version NAK.  Nonce and sequence number are judged by the receiver. */
tm_reason tm_decode(const uint8_t *cobs, size_t n, uint8_t *scratch, tm_dir dir, tm_frame *fr);
/* Encode header + payload into out (>= TM_MAX_WIRE bytes): COBS frame with its 0x00
 * delimiter; returns its length, 0 if the payload is too long.  version 1: no nonce. */
size_t tm_encode(uint8_t version, uint8_t type, uint8_t flags, uint32_t seq, uint32_t timestamp_us,
                 uint32_t nonce, const uint8_t *payload, size_t plen, uint8_t *out);

/* session nonces (drivers/nonce.py): a bijection of the 32-bit integers (MurmurHash3 fmix32) */
uint32_t tm_mix32(uint32_t x);
uint32_t tm_boot_key(uint32_t boot_counter, uint32_t entropy);

/* little-endian field access */
static inline uint32_t tm_get_u32(const uint8_t *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}
static inline int32_t tm_get_i32(const uint8_t *p) { return (int32_t)tm_get_u32(p); }
static inline uint16_t tm_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | p[1] << 8); }
static inline void tm_put_u32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}
static inline void tm_put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }

#endif

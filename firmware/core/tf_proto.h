/* tf_proto.h - the wire protocol of firmware/PROTOCOL.md: CRC-16/CCITT-FALSE, COBS,
 * the 18-byte packet header, and packet encode/decode. Pure functions, no state. */
#ifndef TF_PROTO_H
#define TF_PROTO_H

#include <stddef.h>
#include <stdint.h>

#define TF_MAGIC0 0x54u /* 'T' */
#define TF_MAGIC1 0x46u /* 'F' */
#define TF_VERSION 1u
#define TF_HEADER_LEN 18u
#define TF_CRC_LEN 2u
#define TF_MAX_ROWS 16u
#define TF_MAX_COLS 16u
#define TF_MAX_PAYLOAD 512u
#define TF_MAX_PACKET (TF_HEADER_LEN + TF_MAX_PAYLOAD + TF_CRC_LEN)
/* COBS adds at most one byte per 254 plus one; the wire adds the 0x00 delimiter. */
#define TF_COBS_MAX(n) ((n) + (n) / 254u + 1u)
#define TF_MAX_WIRE (TF_COBS_MAX(TF_MAX_PACKET) + 1u)
#define TF_BROADCAST 0xFFu

/* Packet types: device -> host below 0x10, host -> device from 0x10. */
enum {
    TF_T_DATA = 0x01,
    TF_T_STATUS = 0x02,
    TF_T_IDENT = 0x03,
    TF_T_ACK = 0x04,
    TF_C_START = 0x10,
    TF_C_STOP = 0x11,
    TF_C_SET_RATE = 0x12,
    TF_C_IDENTIFY = 0x13
};

/* Header flags (data frames). */
enum {
    TF_F_SATURATED = 0x01, /* at least one channel at full scale this frame */
    TF_F_DEAD = 0x02,      /* at least one channel is currently flagged dead */
    TF_F_SYNC = 0x04,      /* frame start was latched by the shared sync line */
    TF_F_OVERRUN = 0x08,   /* frames were dropped (TX ring full) before this one */
    TF_F_FIRST = 0x10      /* first data frame since boot or START */
};

/* Status codes (first payload byte of a STATUS packet). */
enum { TF_S_SATURATION = 1, TF_S_DEAD_CHANNEL = 2, TF_S_OVERRUN = 3 };

/* ACK results. */
enum { TF_ACK_OK = 0, TF_ACK_BAD_ARG = 1, TF_ACK_UNKNOWN = 2, TF_ACK_BAD_LENGTH = 3 };

/* Decode errors (negative return values). */
enum {
    TF_E_SHORT = -1,    /* fewer bytes than header + CRC */
    TF_E_MAGIC = -2,
    TF_E_VERSION = -3,
    TF_E_LENGTH = -4,   /* payload_len disagrees with the packet or exceeds the maximum */
    TF_E_CRC = -5,
    TF_E_COBS = -6,
    TF_E_SPACE = -7     /* output buffer too small */
};

typedef struct {
    uint8_t type;
    uint8_t patch_id;
    uint8_t rows;
    uint8_t cols;
    uint8_t flags;
    uint32_t sequence;
    uint32_t timestamp_us;
    uint16_t payload_len;
} tf_header_t;

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0; "123456789" -> 0x29B1. */
uint16_t tf_crc16(const uint8_t *data, size_t len);
uint16_t tf_crc16_update(uint16_t crc, const uint8_t *data, size_t len);

/* COBS (Cheshire & Baker 1999). Encode never writes 0x00 and does not append the
 * delimiter. Return the output length, or TF_E_SPACE / TF_E_COBS. */
int tf_cobs_encode(const uint8_t *in, size_t len, uint8_t *out, size_t cap);
int tf_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t cap);

void tf_put_u16(uint8_t *p, uint16_t v);
void tf_put_u32(uint8_t *p, uint32_t v);
uint16_t tf_get_u16(const uint8_t *p);
uint32_t tf_get_u32(const uint8_t *p);

/* Raw packet (header | payload | crc16 LE), before COBS. Returns its length. */
int tf_packet_build(const tf_header_t *h, const uint8_t *payload, uint8_t *out, size_t cap);
/* Parse and check a raw packet; *payload points into `pkt`. Returns 0 or a TF_E_*. */
int tf_packet_parse(const uint8_t *pkt, size_t len, tf_header_t *h, const uint8_t **payload);
/* Packet -> COBS -> 0x00: the bytes that go on the wire. Returns the wire length. */
int tf_wire_encode(const tf_header_t *h, const uint8_t *payload, uint8_t *out, size_t cap);

#endif

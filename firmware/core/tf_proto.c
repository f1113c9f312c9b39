#include "tf_proto.h"

uint16_t tf_crc16_update(uint16_t crc, const uint8_t *data, size_t len)
{
    size_t i;
    int b;
    for (i = 0; i < len; i++) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (b = 0; b < 8; b++)
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
    return crc;
}

uint16_t tf_crc16(const uint8_t *data, size_t len) { return tf_crc16_update(0xFFFFu, data, len); }

int tf_cobs_encode(const uint8_t *in, size_t len, uint8_t *out, size_t cap)
{
    size_t o = 1, code_at = 0, i;
    uint8_t code = 1;
    if (cap < 1) return TF_E_SPACE;
    for (i = 0; i < len; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code = 1;
            code_at = o++;
            if (o > cap) return TF_E_SPACE;
        } else {
            if (o >= cap) return TF_E_SPACE;
            out[o++] = in[i];
            if (++code == 0xFF) {
                out[code_at] = code;
                code = 1;
                code_at = o++;
                if (o > cap) return TF_E_SPACE;
            }
        }
    }
    out[code_at] = code;
    return (int)o;
}

int tf_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t cap)
{
    size_t i = 0, o = 0, k;
    while (i < len) {
        uint8_t code = in[i++];
        if (code == 0) return TF_E_COBS;
        if (i + (size_t)(code - 1) > len) return TF_E_COBS;
        for (k = 1; k < code; k++) {
            if (in[i] == 0) return TF_E_COBS;
            if (o >= cap) return TF_E_SPACE;
            out[o++] = in[i++];
        }
        if (code != 0xFF && i < len) {
            if (o >= cap) return TF_E_SPACE;
            out[o++] = 0;
        }
    }
    return (int)o;
}

void tf_put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
void tf_put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}
uint16_t tf_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
uint32_t tf_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

int tf_packet_build(const tf_header_t *h, const uint8_t *payload, uint8_t *out, size_t cap)
{
    size_t n = TF_HEADER_LEN + h->payload_len + TF_CRC_LEN, i;
    if (h->payload_len > TF_MAX_PAYLOAD) return TF_E_LENGTH;
    if (cap < n) return TF_E_SPACE;
    out[0] = TF_MAGIC0; out[1] = TF_MAGIC1; out[2] = TF_VERSION; out[3] = h->type;
    out[4] = h->patch_id; out[5] = h->rows; out[6] = h->cols; out[7] = h->flags;
    tf_put_u32(out + 8, h->sequence);
    tf_put_u32(out + 12, h->timestamp_us);
    tf_put_u16(out + 16, h->payload_len);
    for (i = 0; i < h->payload_len; i++) out[TF_HEADER_LEN + i] = payload[i];
    tf_put_u16(out + TF_HEADER_LEN + h->payload_len, tf_crc16(out, TF_HEADER_LEN + h->payload_len));
    return (int)n;
}

int tf_packet_parse(const uint8_t *pkt, size_t len, tf_header_t *h, const uint8_t **payload)
{
    uint16_t plen;
    if (len < TF_HEADER_LEN + TF_CRC_LEN) return TF_E_SHORT;
    if (pkt[0] != TF_MAGIC0 || pkt[1] != TF_MAGIC1) return TF_E_MAGIC;
    if (pkt[2] != TF_VERSION) return TF_E_VERSION;
    plen = tf_get_u16(pkt + 16);
    if (plen > TF_MAX_PAYLOAD || (size_t)plen + TF_HEADER_LEN + TF_CRC_LEN != len) return TF_E_LENGTH;
    if (tf_crc16(pkt, TF_HEADER_LEN + plen) != tf_get_u16(pkt + TF_HEADER_LEN + plen)) return TF_E_CRC;
    h->type = pkt[3]; h->patch_id = pkt[4]; h->rows = pkt[5]; h->cols = pkt[6]; h->flags = pkt[7];
    h->sequence = tf_get_u32(pkt + 8);
    h->timestamp_us = tf_get_u32(pkt + 12);
    h->payload_len = plen;
    if (payload) *payload = pkt + TF_HEADER_LEN;
    return 0;
}

int tf_wire_encode(const tf_header_t *h, const uint8_t *payload, uint8_t *out, size_t cap)
{
    uint8_t pkt[TF_MAX_PACKET];
    int n = tf_packet_build(h, payload, pkt, sizeof pkt), m;
    if (n < 0) return n;
    m = tf_cobs_encode(pkt, (size_t)n, out, cap);
    if (m < 0) return m;
    if ((size_t)m + 1 > cap) return TF_E_SPACE;
    out[m] = 0x00;
    return m + 1;
}

#include "tf_core.h"

#include <string.h>

void tf_config_default(tf_config_t *cfg)
{
    memset(cfg, 0, sizeof *cfg);
    cfg->patch_id = 0;
    cfg->rows = 10;
    cfg->cols = 10;
    cfg->rate_hz = 200;
    cfg->row_settle_us = 10;
    cfg->col_settle_us = 4;
    cfg->adc_us = 10;
    cfg->uart_baud = 2000000;
    cfg->sync_mode = TF_SYNC_NONE;
    cfg->sat_threshold = 4090;
    cfg->dead_threshold = 8;
    cfg->dead_frames = 50;
    cfg->autostart = 1;
    strncpy(cfg->name, "tactoflow", TF_NAME_LEN - 1);
}

uint32_t tf_scan_time_us(const tf_config_t *cfg)
{
    return (uint32_t)cfg->rows * cfg->row_settle_us +
           (uint32_t)cfg->rows * cfg->cols * ((uint32_t)cfg->col_settle_us + cfg->adc_us);
}

static uint32_t data_wire_bytes(const tf_config_t *cfg)
{
    uint32_t pkt = TF_HEADER_LEN + 2u * cfg->rows * cfg->cols + TF_CRC_LEN;
    return TF_COBS_MAX(pkt) + 1u;
}

int tf_rate_check(const tf_config_t *cfg, uint16_t rate_hz)
{
    if (rate_hz < TF_RATE_MIN || rate_hz > TF_RATE_MAX) return TF_ACK_BAD_ARG;
    /* The scan must fit 90 % of the period, leaving time for encoding and the loop. */
    if ((uint64_t)tf_scan_time_us(cfg) * rate_hz * 10u > 9000000u) return TF_ACK_BAD_ARG;
    /* 8N1: 10 bits per byte on the wire. */
    if ((uint64_t)data_wire_bytes(cfg) * rate_hz * 10u > cfg->uart_baud) return TF_ACK_BAD_ARG;
    return TF_ACK_OK;
}

static void set_period(tf_core_t *c, uint16_t rate_hz)
{
    c->cfg.rate_hz = rate_hz;
    c->period_us = 1000000u / rate_hz;
    c->period_frac = 1000000u % rate_hz;
    c->frac_acc = 0;
}

int tf_core_init(tf_core_t *c, const tf_config_t *cfg, const tf_hal_t *hal)
{
    memset(c, 0, sizeof *c);
    if (cfg->rows == 0 || cfg->cols == 0 || cfg->rows > TF_MAX_ROWS || cfg->cols > TF_MAX_COLS)
        return -1;
    if (tf_rate_check(cfg, cfg->rate_hz) != TF_ACK_OK) return -1;
    c->cfg = *cfg;
    c->cfg.name[TF_NAME_LEN - 1] = '\0';
    c->hal = *hal;
    tf_ring_init(&c->tx, c->tx_store, sizeof c->tx_store);
    set_period(c, cfg->rate_hz);
    if (cfg->autostart) tf_core_start(c);
    return 0;
}

void tf_core_start(tf_core_t *c)
{
    if (c->running) return;
    c->running = 1;
    c->first = 1;
    c->sync_pending = 0;
    c->next_due = c->hal.micros(c->hal.ctx);
    c->frac_acc = 0;
}

void tf_core_stop(tf_core_t *c) { c->running = 0; }

int tf_core_set_rate(tf_core_t *c, uint16_t rate_hz)
{
    int r = tf_rate_check(&c->cfg, rate_hz);
    if (r != TF_ACK_OK) return r;
    set_period(c, rate_hz);
    c->next_due = c->hal.micros(c->hal.ctx);
    return TF_ACK_OK;
}

void tf_scan_frame(const tf_config_t *cfg, const tf_hal_t *hal, uint16_t *out)
{
    uint8_t r, col;
    for (r = 0; r < cfg->rows; r++) {
        hal->mux_select_row(hal->ctx, r);
        hal->delay_us(hal->ctx, cfg->row_settle_us);
        for (col = 0; col < cfg->cols; col++) {
            hal->mux_select_col(hal->ctx, col);
            hal->delay_us(hal->ctx, cfg->col_settle_us);
            out[(size_t)r * cfg->cols + col] = (uint16_t)(hal->adc_read(hal->ctx) & 0x0FFFu);
        }
    }
}

/* Queue one packet; a full ring drops it (counted by the caller for data frames). */
static int queue_packet(tf_core_t *c, const tf_header_t *h, const uint8_t *payload)
{
    uint8_t wire[TF_MAX_WIRE];
    int n = tf_wire_encode(h, payload, wire, sizeof wire);
    if (n < 0) return -1;
    return tf_ring_push(&c->tx, wire, (size_t)n);
}

static void header_for(const tf_core_t *c, tf_header_t *h, uint8_t type, uint16_t plen)
{
    h->type = type;
    h->patch_id = c->cfg.patch_id;
    h->rows = c->cfg.rows;
    h->cols = c->cfg.cols;
    h->flags = 0;
    /* Non-data packets carry the sequence of the last data frame sent. */
    h->sequence = c->sequence ? c->sequence - 1u : 0u;
    h->timestamp_us = c->last_ts;
    h->payload_len = plen;
}

static void queue_status(tf_core_t *c, uint8_t code, uint16_t count, const uint8_t *map)
{
    uint8_t p[4 + TF_MAX_ROWS * TF_MAX_COLS / 8];
    size_t nmap = ((size_t)c->cfg.rows * c->cfg.cols + 7u) / 8u, i;
    tf_header_t h;
    p[0] = code;
    p[1] = 0;
    tf_put_u16(p + 2, count);
    for (i = 0; i < nmap; i++) p[4 + i] = map ? map[i] : 0;
    header_for(c, &h, TF_T_STATUS, (uint16_t)(4 + nmap));
    (void)queue_packet(c, &h, p); /* a lost status is re-sent on the next change */
}

/* Queue a data frame, preceded by the OVERRUN status when frames were dropped before
 * it; both go in or neither does, so the status always comes with the flagged frame. */
static int push_data(tf_core_t *c, const tf_header_t *h, const uint8_t *payload)
{
    uint8_t wire[TF_MAX_WIRE], st[4 + TF_MAX_ROWS * TF_MAX_COLS / 8];
    int n = tf_wire_encode(h, payload, wire, sizeof wire), m;
    uint8_t swire[64];
    size_t nmap = ((size_t)c->cfg.rows * c->cfg.cols + 7u) / 8u;
    tf_header_t sh;
    if (n < 0) return -1;
    if (!c->overrun_pending) return tf_ring_push(&c->tx, wire, (size_t)n);
    memset(st, 0, sizeof st);
    st[0] = TF_S_OVERRUN;
    tf_put_u16(st + 2, (uint16_t)(c->overrun_pending > 0xFFFFu ? 0xFFFFu : c->overrun_pending));
    header_for(c, &sh, TF_T_STATUS, (uint16_t)(4 + nmap));
    m = tf_wire_encode(&sh, st, swire, sizeof swire);
    if (m < 0 || tf_ring_free(&c->tx) < (size_t)(n + m)) return -1;
    (void)tf_ring_push(&c->tx, swire, (size_t)m);
    return tf_ring_push(&c->tx, wire, (size_t)n);
}

static uint16_t popcount_map(const uint8_t *map, size_t nbytes)
{
    uint16_t n = 0;
    size_t i;
    for (i = 0; i < nbytes; i++) {
        uint8_t b = map[i];
        while (b) { n += b & 1u; b >>= 1; }
    }
    return n;
}

static void do_frame(tf_core_t *c, uint32_t ts, uint8_t flags)
{
    size_t n = (size_t)c->cfg.rows * c->cfg.cols, i, nmap = (n + 7u) / 8u;
    uint8_t sat[TF_MAX_ROWS * TF_MAX_COLS / 8], dead[TF_MAX_ROWS * TF_MAX_COLS / 8];
    uint8_t payload[2 * TF_MAX_ROWS * TF_MAX_COLS];
    tf_header_t h;

    if (c->cfg.sync_mode == TF_SYNC_MASTER && c->hal.sync_write) c->hal.sync_write(c->hal.ctx, 1);
    tf_scan_frame(&c->cfg, &c->hal, c->raw);
    if (c->cfg.sync_mode == TF_SYNC_MASTER && c->hal.sync_write) c->hal.sync_write(c->hal.ctx, 0);

    memset(sat, 0, sizeof sat);
    memset(dead, 0, sizeof dead);
    for (i = 0; i < n; i++) {
        uint16_t v = c->raw[i];
        if (v >= c->cfg.sat_threshold) sat[i / 8] |= (uint8_t)(1u << (i % 8));
        if (v <= c->cfg.dead_threshold) {
            if (c->low_run[i] < 0xFFFFu) c->low_run[i]++;
        } else {
            c->low_run[i] = 0;
        }
        if (c->low_run[i] >= c->cfg.dead_frames) dead[i / 8] |= (uint8_t)(1u << (i % 8));
        tf_put_u16(payload + 2 * i, v);
    }
    if (popcount_map(sat, nmap)) flags |= TF_F_SATURATED;
    if (popcount_map(dead, nmap)) flags |= TF_F_DEAD;
    if (c->first) flags |= TF_F_FIRST;
    if (c->overrun_pending) flags |= TF_F_OVERRUN;

    c->last_ts = ts;
    header_for(c, &h, TF_T_DATA, (uint16_t)(2 * n));
    h.sequence = c->sequence;
    h.flags = flags;
    c->count.frames++;
    if (push_data(c, &h, payload) != 0) {
        c->count.dropped++;
        c->overrun_pending++;
    } else {
        c->overrun_pending = 0;
        c->first = 0;
    }
    c->sequence++; /* a dropped frame still uses its number: the host sees the gap */

    if (memcmp(sat, c->sat_map, nmap) != 0) {
        memcpy(c->sat_map, sat, nmap);
        queue_status(c, TF_S_SATURATION, popcount_map(sat, nmap), sat);
    }
    if (memcmp(dead, c->dead_map, nmap) != 0) {
        memcpy(c->dead_map, dead, nmap);
        queue_status(c, TF_S_DEAD_CHANNEL, popcount_map(dead, nmap), dead);
    }
}

void tf_core_sync_edge(tf_core_t *c, uint32_t ts_us)
{
    c->sync_ts = ts_us;
    c->sync_pending = 1;
}

uint32_t tf_core_us_until_due(const tf_core_t *c)
{
    int32_t d;
    if (!c->running || c->cfg.sync_mode == TF_SYNC_SLAVE) return 0xFFFFFFFFu;
    d = (int32_t)(c->next_due - c->hal.micros(c->hal.ctx));
    return d > 0 ? (uint32_t)d : 0u;
}

static void drain(tf_core_t *c)
{
    const uint8_t *p;
    size_t n, w;
    while ((n = tf_ring_peek(&c->tx, &p)) > 0) {
        w = c->hal.uart_write(c->hal.ctx, p, n);
        tf_ring_consume(&c->tx, w);
        if (w < n) break;
    }
}

void tf_core_poll(tf_core_t *c)
{
    if (c->running) {
        if (c->cfg.sync_mode == TF_SYNC_SLAVE) {
            if (c->sync_pending) {
                uint32_t ts = c->sync_ts;
                c->sync_pending = 0;
                do_frame(c, ts, TF_F_SYNC);
            }
        } else {
            uint32_t now = c->hal.micros(c->hal.ctx);
            if ((int32_t)(now - c->next_due) >= 0) {
                uint32_t ts = now;
                do_frame(c, ts, c->cfg.sync_mode == TF_SYNC_MASTER ? TF_F_SYNC : 0);
                c->next_due += c->period_us;
                c->frac_acc += c->period_frac;
                if (c->frac_acc >= c->cfg.rate_hz) { c->frac_acc -= c->cfg.rate_hz; c->next_due++; }
                /* More than a period behind: skip ahead instead of bursting to catch up. */
                if ((int32_t)(now - c->next_due) >= (int32_t)c->period_us) {
                    c->count.late++;
                    c->next_due = now + c->period_us;
                }
            }
        }
    }
    drain(c);
}

static void send_ack(tf_core_t *c, uint8_t cmd, uint8_t result, uint32_t cmd_seq)
{
    uint8_t p[6];
    tf_header_t h;
    p[0] = cmd;
    p[1] = result;
    tf_put_u32(p + 2, cmd_seq);
    header_for(c, &h, TF_T_ACK, sizeof p);
    (void)queue_packet(c, &h, p);
}

static void send_ident(tf_core_t *c)
{
    uint8_t p[12 + TF_NAME_LEN];
    tf_header_t h;
    memset(p, 0, sizeof p);
    p[0] = TF_FW_MAJOR;
    p[1] = TF_FW_MINOR;
    p[2] = (uint8_t)(TF_I2C_BASE + c->cfg.patch_id);
    p[3] = (uint8_t)c->cfg.sync_mode;
    tf_put_u16(p + 4, c->cfg.rate_hz);
    tf_put_u16(p + 6, c->cfg.row_settle_us);
    tf_put_u16(p + 8, c->cfg.col_settle_us);
    p[10] = 12; /* ADC bits */
    p[11] = (uint8_t)(c->running ? 1 : 0);
    memcpy(p + 12, c->cfg.name, strlen(c->cfg.name));
    header_for(c, &h, TF_T_IDENT, sizeof p);
    (void)queue_packet(c, &h, p);
}

static void handle_packet(tf_core_t *c, const uint8_t *pkt, size_t len)
{
    tf_header_t h;
    const uint8_t *arg;
    if (tf_packet_parse(pkt, len, &h, &arg) != 0) { c->count.rx_bad++; return; }
    if (h.patch_id != c->cfg.patch_id && h.patch_id != TF_BROADCAST) { c->count.rx_ignored++; return; }
    c->count.commands++;
    switch (h.type) {
    case TF_C_START:
        if (h.payload_len != 0) { send_ack(c, h.type, TF_ACK_BAD_LENGTH, h.sequence); return; }
        tf_core_start(c);
        send_ack(c, h.type, TF_ACK_OK, h.sequence);
        break;
    case TF_C_STOP:
        if (h.payload_len != 0) { send_ack(c, h.type, TF_ACK_BAD_LENGTH, h.sequence); return; }
        tf_core_stop(c);
        send_ack(c, h.type, TF_ACK_OK, h.sequence);
        break;
    case TF_C_SET_RATE:
        if (h.payload_len != 2) { send_ack(c, h.type, TF_ACK_BAD_LENGTH, h.sequence); return; }
        send_ack(c, h.type, (uint8_t)tf_core_set_rate(c, tf_get_u16(arg)), h.sequence);
        break;
    case TF_C_IDENTIFY:
        send_ident(c);
        send_ack(c, h.type, TF_ACK_OK, h.sequence);
        break;
    default:
        c->count.commands--;
        send_ack(c, h.type, TF_ACK_UNKNOWN, h.sequence);
        break;
    }
}

void tf_core_rx(tf_core_t *c, const uint8_t *data, size_t len)
{
    size_t i;
    uint8_t pkt[TF_MAX_PACKET];
    for (i = 0; i < len; i++) {
        uint8_t b = data[i];
        if (b != 0x00) {
            if (c->rx_len < sizeof c->rx_buf) c->rx_buf[c->rx_len++] = b;
            else c->rx_overflow = 1;
            continue;
        }
        if (c->rx_overflow) {
            c->count.rx_bad++;
        } else if (c->rx_len > 0) {
            int n = tf_cobs_decode(c->rx_buf, c->rx_len, pkt, sizeof pkt);
            if (n < 0) c->count.rx_bad++;
            else handle_packet(c, pkt, (size_t)n);
        }
        c->rx_len = 0;
        c->rx_overflow = 0;
    }
}

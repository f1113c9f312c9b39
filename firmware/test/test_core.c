/* test_core.c - unit tests of the portable core against a fake HAL with simulated time.
 * Usage: test_core [VECTOR.hex ...]   (the Makefile passes every vector file) */
#define _POSIX_C_SOURCE 200809L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_core.h"
#include "tf_proto.h"
#include "tf_ring.h"
#include "tf_test.h"

int tf_test_failures = 0;
int tf_test_checks = 0;

/* ---- fake HAL ------------------------------------------------------------------- */

typedef struct fake {
    uint32_t now;
    uint8_t row, col;
    uint16_t field[TF_MAX_ROWS * TF_MAX_COLS];
    uint8_t cols;
    char log[8192];
    size_t log_len;
    int logging;
    uint8_t out[1 << 20];
    size_t out_len;
    size_t uart_budget; /* bytes accepted per write call; (size_t)-1 = unlimited */
    int sync_level, sync_edges;
    tf_core_t *slave;   /* rising edges here go to this core's sync input */
} fake_t;

static void logc(fake_t *f, const char *s)
{
    size_t n = strlen(s);
    if (f->logging && f->log_len + n < sizeof f->log) { memcpy(f->log + f->log_len, s, n); f->log_len += n; }
}
static void f_row(void *ctx, uint8_t r) { fake_t *f = ctx; char b[8]; f->row = r; snprintf(b, sizeof b, "R%u ", r); logc(f, b); }
static void f_col(void *ctx, uint8_t c) { fake_t *f = ctx; char b[8]; f->col = c; snprintf(b, sizeof b, "C%u ", c); logc(f, b); }
static uint16_t f_adc(void *ctx) { fake_t *f = ctx; logc(f, "A "); f->now += 10; return f->field[f->row * f->cols + f->col]; }
static uint32_t f_micros(void *ctx) { return ((fake_t *)ctx)->now; }
static void f_delay(void *ctx, uint32_t us) { fake_t *f = ctx; char b[24]; f->now += us; snprintf(b, sizeof b, "D%lu ", (unsigned long)us); logc(f, b); }
static void f_sync(void *ctx, int level)
{
    fake_t *f = ctx;
    if (level && !f->sync_level) {
        f->sync_edges++;
        if (f->slave) tf_core_sync_edge(f->slave, f->now);
    }
    f->sync_level = level;
}
static size_t f_uart(void *ctx, const uint8_t *b, size_t n)
{
    fake_t *f = ctx;
    if (n > f->uart_budget) n = f->uart_budget;
    if (f->out_len + n > sizeof f->out) n = sizeof f->out - f->out_len;
    memcpy(f->out + f->out_len, b, n);
    f->out_len += n;
    return n;
}

static tf_hal_t fake_hal(fake_t *f)
{
    tf_hal_t h;
    memset(f, 0, sizeof *f);
    f->cols = 10;
    f->uart_budget = (size_t)-1;
    h.ctx = f; h.mux_select_row = f_row; h.mux_select_col = f_col; h.adc_read = f_adc;
    h.micros = f_micros; h.delay_us = f_delay; h.sync_write = f_sync; h.uart_write = f_uart;
    return h;
}

/* Decoded packets of a byte stream. */
typedef struct {
    tf_header_t h;
    uint8_t payload[TF_MAX_PAYLOAD];
} pkt_t;

static size_t decode_all(const uint8_t *s, size_t n, pkt_t *out, size_t max, int *bad)
{
    size_t i, start = 0, k = 0;
    uint8_t raw[TF_MAX_PACKET];
    *bad = 0;
    for (i = 0; i < n; i++) {
        if (s[i] != 0) continue;
        if (i > start) {
            int m = tf_cobs_decode(s + start, i - start, raw, sizeof raw);
            const uint8_t *pl;
            if (m < 0 || tf_packet_parse(raw, (size_t)m, &out[k].h, &pl) != 0) {
                (*bad)++;
            } else if (k < max) {
                memcpy(out[k].payload, pl, out[k].h.payload_len);
                k++;
            }
        }
        start = i + 1;
    }
    return k;
}

static pkt_t g_pk[4096];

static void send_cmd(tf_core_t *c, uint8_t type, uint8_t patch, uint32_t seq, const uint8_t *arg, uint16_t alen)
{
    tf_header_t h;
    uint8_t w[TF_MAX_WIRE];
    int n;
    memset(&h, 0, sizeof h);
    h.type = type; h.patch_id = patch; h.sequence = seq; h.payload_len = alen;
    n = tf_wire_encode(&h, arg, w, sizeof w);
    tf_core_rx(c, w, (size_t)n);
}

/* ---- protocol -------------------------------------------------------------------- */

static void test_crc_known_answer(void)
{
    CHECK_EQ(tf_crc16((const uint8_t *)"123456789", 9), 0x29B1);
    CHECK_EQ(tf_crc16((const uint8_t *)"", 0), 0xFFFF);
}

static void test_cobs_known_answers(void)
{
    uint8_t out[600], in[300];
    static const uint8_t a[] = {0x00}, ea[] = {0x01, 0x01};
    static const uint8_t b[] = {0x11, 0x22, 0x00, 0x33}, eb[] = {0x03, 0x11, 0x22, 0x02, 0x33};
    int n, i;
    n = tf_cobs_encode(a, sizeof a, out, sizeof out);
    CHECK_EQ(n, 2); CHECK(memcmp(out, ea, 2) == 0);
    n = tf_cobs_encode(b, sizeof b, out, sizeof out);
    CHECK_EQ(n, 5); CHECK(memcmp(out, eb, 5) == 0);
    for (i = 0; i < 254; i++) in[i] = (uint8_t)(i + 1);
    n = tf_cobs_encode(in, 254, out, sizeof out);
    CHECK_EQ(n, 256); CHECK_EQ(out[0], 0xFF); CHECK_EQ(out[255], 0x01);
    n = tf_cobs_encode(in, 254, out, 255);
    CHECK_EQ(n, TF_E_SPACE);
}

static void test_cobs_roundtrip_random(void)
{
    static uint8_t in[700], enc[800], dec[800];
    int trial, i;
    srand(1);
    for (trial = 0; trial < 2000; trial++) {
        int len = rand() % 700, n, m, zeros = trial % 3;
        for (i = 0; i < len; i++) in[i] = zeros == 0 ? (uint8_t)(1 + rand() % 255) : (uint8_t)(rand() % (zeros == 1 ? 256 : 3));
        n = tf_cobs_encode(in, (size_t)len, enc, sizeof enc);
        CHECK(n > 0 && (size_t)n <= TF_COBS_MAX((size_t)len));
        CHECK(memchr(enc, 0, (size_t)n) == NULL);
        m = tf_cobs_decode(enc, (size_t)n, dec, sizeof dec);
        CHECK_EQ(m, len);
        CHECK(memcmp(in, dec, (size_t)len) == 0);
        if (tf_test_failures) return;
    }
}

static void test_cobs_decode_rejects_bad_input(void)
{
    static const uint8_t zero_inside[] = {0x03, 0x11, 0x00}, overrun[] = {0x05, 0x11, 0x22}, zero_code[] = {0x00};
    uint8_t out[16];
    CHECK_EQ(tf_cobs_decode(zero_inside, sizeof zero_inside, out, sizeof out), TF_E_COBS);
    CHECK_EQ(tf_cobs_decode(overrun, sizeof overrun, out, sizeof out), TF_E_COBS);
    CHECK_EQ(tf_cobs_decode(zero_code, sizeof zero_code, out, sizeof out), TF_E_COBS);
}

static void test_packet_rejects_every_single_bit_flip(void)
{
    uint8_t p[200], pkt[TF_MAX_PACKET];
    tf_header_t h = {TF_T_DATA, 2, 10, 10, 0, 5, 77, 200}, g;
    int n, bit, ok = 0;
    for (n = 0; n < 200; n++) p[n] = (uint8_t)(n * 7);
    n = tf_packet_build(&h, p, pkt, sizeof pkt);
    CHECK_EQ(n, 220);
    CHECK_EQ(tf_packet_parse(pkt, (size_t)n, &g, NULL), 0);
    for (bit = 0; bit < n * 8; bit++) {
        pkt[bit / 8] ^= (uint8_t)(1u << (bit % 8));
        if (tf_packet_parse(pkt, (size_t)n, &g, NULL) == 0) ok++;
        pkt[bit / 8] ^= (uint8_t)(1u << (bit % 8));
    }
    CHECK_EQ(ok, 0);
}

/* ---- vectors shared with tests/test_protocol_vectors.py ---------------------------- */

static int hexval(int ch)
{
    if (ch >= '0' && ch <= '9') return ch - '0';
    if (ch >= 'a' && ch <= 'f') return ch - 'a' + 10;
    if (ch >= 'A' && ch <= 'F') return ch - 'A' + 10;
    return -1;
}

static size_t parse_hex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    while (s[0] && s[1] && hexval(s[0]) >= 0 && hexval(s[1]) >= 0 && n < cap) {
        out[n++] = (uint8_t)(hexval(s[0]) * 16 + hexval(s[1]));
        s += 2;
    }
    return n;
}

static int check_vector(const char *path)
{
    FILE *f = fopen(path, "r");
    char line[2048], expect[32] = "";
    static uint8_t wire[4096], payload[TF_MAX_PAYLOAD], enc[TF_MAX_WIRE], raw[TF_MAX_PACKET];
    size_t wlen = 0, plen = 0;
    tf_header_t h, g;
    const uint8_t *pl;
    int before = tf_test_failures, n, r;
    memset(&h, 0, sizeof h);
    if (!f) { perror(path); tf_test_failures++; return 1; }
    while (fgets(line, sizeof line, f)) {
        unsigned long v;
        char key[32], val[1100];
        line[strcspn(line, "\r\n")] = 0;
        if (line[0] == '#') {
            if (sscanf(line, "# %31[^:]: %1099s", key, val) != 2) continue;
            v = strtoul(val, NULL, 0);
            if (!strcmp(key, "expect")) { val[sizeof expect - 1] = 0; strcpy(expect, val); }
            else if (!strcmp(key, "type")) h.type = (uint8_t)v;
            else if (!strcmp(key, "patch_id")) h.patch_id = (uint8_t)v;
            else if (!strcmp(key, "rows")) h.rows = (uint8_t)v;
            else if (!strcmp(key, "cols")) h.cols = (uint8_t)v;
            else if (!strcmp(key, "flags")) h.flags = (uint8_t)v;
            else if (!strcmp(key, "sequence")) h.sequence = (uint32_t)v;
            else if (!strcmp(key, "timestamp_us")) h.timestamp_us = (uint32_t)v;
            else if (!strcmp(key, "payload_len")) h.payload_len = (uint16_t)v;
            else if (!strcmp(key, "payload")) plen = parse_hex(val, payload, sizeof payload);
        } else if (line[0]) {
            wlen += parse_hex(line, wire + wlen, sizeof wire - wlen);
        }
    }
    fclose(f);
    CHECK(wlen > 0 && wire[wlen - 1] == 0x00);
    CHECK(memchr(wire, 0, wlen - 1) == NULL);
    n = tf_cobs_decode(wire, wlen - 1, raw, sizeof raw);
    r = n < 0 ? n : tf_packet_parse(raw, (size_t)n, &g, &pl);
    if (!strcmp(expect, "ok")) {
        CHECK_EQ(plen, h.payload_len);
        n = tf_wire_encode(&h, payload, enc, sizeof enc);
        CHECK_EQ(n, wlen);
        CHECK(n > 0 && memcmp(enc, wire, wlen) == 0);
        CHECK_EQ(r, 0);
        if (r == 0) {
            CHECK_EQ(g.type, h.type); CHECK_EQ(g.patch_id, h.patch_id); CHECK_EQ(g.rows, h.rows);
            CHECK_EQ(g.cols, h.cols); CHECK_EQ(g.flags, h.flags); CHECK_EQ(g.sequence, h.sequence);
            CHECK_EQ(g.timestamp_us, h.timestamp_us); CHECK_EQ(g.payload_len, h.payload_len);
            CHECK(memcmp(pl, payload, plen) == 0);
        }
    } else if (!strcmp(expect, "crc")) {
        CHECK_EQ(r, TF_E_CRC);
    } else if (!strcmp(expect, "version")) {
        CHECK_EQ(r, TF_E_VERSION);
    } else if (!strcmp(expect, "length")) {
        CHECK_EQ(r, TF_E_LENGTH);
    } else if (!strcmp(expect, "cobs")) {
        CHECK_EQ(r, TF_E_COBS);
    } else {
        fprintf(stderr, "%s: unknown expect '%s'\n", path, expect);
        tf_test_failures++;
    }
    if (tf_test_failures != before) fprintf(stderr, "  in vector %s\n", path);
    return tf_test_failures != before;
}

/* ---- ring ------------------------------------------------------------------------ */

static void test_ring_wraps_and_is_all_or_nothing(void)
{
    uint8_t store[10], got[32];
    const uint8_t *p;
    tf_ring_t r;
    size_t n, k = 0;
    tf_ring_init(&r, store, sizeof store);
    CHECK_EQ(tf_ring_push(&r, (const uint8_t *)"abcdefg", 7), 0);
    tf_ring_consume(&r, 5);
    CHECK_EQ(tf_ring_push(&r, (const uint8_t *)"hijklmno", 8), 0);
    CHECK_EQ(tf_ring_used(&r), 10);
    CHECK_EQ(tf_ring_push(&r, (const uint8_t *)"x", 1), -1);
    while ((n = tf_ring_peek(&r, &p)) > 0) { memcpy(got + k, p, n); k += n; tf_ring_consume(&r, n); }
    CHECK_EQ(k, 10);
    CHECK(memcmp(got, "fghijklmno", 10) == 0);
}

/* ---- scan, pacing, commands, status, sync ------------------------------------------ */

static void test_scan_schedule_order_and_settling(void)
{
    fake_t f;
    tf_hal_t hal = fake_hal(&f);
    tf_config_t cfg;
    uint16_t out[100];
    char expect[8192];
    size_t k = 0;
    int r, c;
    tf_config_default(&cfg);
    cfg.rows = 3; cfg.cols = 2; f.cols = 2;
    for (r = 0; r < 6; r++) f.field[r] = (uint16_t)(100 + r);
    f.logging = 1;
    tf_scan_frame(&cfg, &hal, out);
    for (r = 0; r < 3; r++) {
        k += (size_t)snprintf(expect + k, sizeof expect - k, "R%d D%u ", r, cfg.row_settle_us);
        for (c = 0; c < 2; c++) k += (size_t)snprintf(expect + k, sizeof expect - k, "C%d D%u A ", c, cfg.col_settle_us);
    }
    f.log[f.log_len] = 0;
    CHECK(strcmp(f.log, expect) == 0);
    for (r = 0; r < 6; r++) CHECK_EQ(out[r], 100 + r);
}

static void test_rate_limits(void)
{
    tf_config_t cfg;
    tf_config_default(&cfg);
    CHECK_EQ(tf_scan_time_us(&cfg), 10 * 10 + 100 * 14);
    CHECK_EQ(tf_rate_check(&cfg, 200), TF_ACK_OK);
    CHECK_EQ(tf_rate_check(&cfg, 500), TF_ACK_OK);
    CHECK_EQ(tf_rate_check(&cfg, 199), TF_ACK_BAD_ARG);
    CHECK_EQ(tf_rate_check(&cfg, 501), TF_ACK_BAD_ARG);
    cfg.col_settle_us = 20; /* 100 * 30 us = 3 ms: too slow for 500 Hz, fine for 250 */
    CHECK_EQ(tf_rate_check(&cfg, 500), TF_ACK_BAD_ARG);
    CHECK_EQ(tf_rate_check(&cfg, 250), TF_ACK_OK);
    tf_config_default(&cfg);
    cfg.uart_baud = 921600; /* 224 B * 500 Hz * 10 bit = 1.12 Mbit/s */
    CHECK_EQ(tf_rate_check(&cfg, 500), TF_ACK_BAD_ARG);
    CHECK_EQ(tf_rate_check(&cfg, 400), TF_ACK_OK);
}

static size_t run_for(tf_core_t *c, fake_t *f, uint32_t us)
{
    uint32_t end = f->now + us;
    size_t polls = 0;
    while ((int32_t)(f->now - end) < 0) {
        tf_core_poll(c);
        f->now += 7;
        polls++;
    }
    return polls;
}

static void check_pacing(uint16_t rate, uint32_t t0)
{
    static fake_t f;
    static tf_core_t c;
    tf_hal_t hal = fake_hal(&f);
    tf_config_t cfg;
    size_t n, i;
    int bad;
    f.now = t0;
    for (i = 0; i < 100; i++) f.field[i] = 2000;
    tf_config_default(&cfg);
    cfg.rate_hz = rate;
    CHECK_EQ(tf_core_init(&c, &cfg, &hal), 0);
    run_for(&c, &f, 1000000u);
    n = decode_all(f.out, f.out_len, g_pk, 4096, &bad);
    CHECK_EQ(bad, 0);
    CHECK(n >= (size_t)rate - 1 && n <= (size_t)rate + 1);
    CHECK_EQ(c.count.late, 0);
    for (i = 0; i < n; i++) {
        CHECK_EQ(g_pk[i].h.type, TF_T_DATA);
        CHECK_EQ(g_pk[i].h.sequence, i);
        CHECK_EQ(g_pk[i].h.flags & TF_F_FIRST, i == 0 ? TF_F_FIRST : 0);
        if (i > 0) {
            uint32_t dt = g_pk[i].h.timestamp_us - g_pk[i - 1].h.timestamp_us;
            CHECK(dt >= 1000000u / rate - 7 && dt <= 1000000u / rate + 8);
        }
    }
    /* No drift over a second: the fractional period is accumulated. */
    if (n > 1) {
        uint32_t span = g_pk[n - 1].h.timestamp_us - g_pk[0].h.timestamp_us;
        uint32_t ideal = (uint32_t)(((uint64_t)(n - 1) * 1000000u) / rate);
        CHECK(span + 8 >= ideal && span <= ideal + 8);
    }
}

static void test_pacing_200_300_500_hz(void)
{
    check_pacing(200, 1000);
    check_pacing(300, 1000);
    check_pacing(500, 1000);
}

static void test_pacing_across_micros_wrap(void) { check_pacing(333, 0xFFFFFFFFu - 400000u); }

static void test_commands(void)
{
    static fake_t f;
    static tf_core_t c;
    tf_hal_t hal = fake_hal(&f);
    tf_config_t cfg;
    uint8_t arg[2];
    size_t n, i;
    int bad, acks = 0, idents = 0, data = 0;
    tf_config_default(&cfg);
    cfg.patch_id = 3;
    cfg.autostart = 0;
    strcpy(cfg.name, "unit");
    CHECK_EQ(tf_core_init(&c, &cfg, &hal), 0);
    run_for(&c, &f, 20000);
    CHECK_EQ(f.out_len, 0); /* not started: silent */

    send_cmd(&c, TF_C_IDENTIFY, 3, 1, NULL, 0);
    send_cmd(&c, TF_C_START, TF_BROADCAST, 2, NULL, 0);
    run_for(&c, &f, 20000);
    CHECK(c.running);
    tf_put_u16(arg, 250); send_cmd(&c, TF_C_SET_RATE, 3, 3, arg, 2);
    CHECK_EQ(c.cfg.rate_hz, 250);
    tf_put_u16(arg, 600); send_cmd(&c, TF_C_SET_RATE, 3, 4, arg, 2);
    CHECK_EQ(c.cfg.rate_hz, 250);
    send_cmd(&c, TF_C_SET_RATE, 3, 5, arg, 1);
    send_cmd(&c, 0x1F, 3, 6, NULL, 0);
    send_cmd(&c, TF_C_STOP, 4, 7, NULL, 0); /* another patch: ignored */
    CHECK(c.running);
    CHECK_EQ(c.count.rx_ignored, 1);
    send_cmd(&c, TF_C_STOP, 3, 8, NULL, 0);
    CHECK(!c.running);
    tf_core_poll(&c);

    n = decode_all(f.out, f.out_len, g_pk, 4096, &bad);
    CHECK_EQ(bad, 0);
    for (i = 0; i < n; i++) {
        const pkt_t *p = &g_pk[i];
        if (p->h.type == TF_T_DATA) data++;
        if (p->h.type == TF_T_IDENT) {
            idents++;
            CHECK_EQ(p->payload[2], TF_I2C_BASE + 3);
            CHECK_EQ(tf_get_u16(p->payload + 4), 200);
            CHECK_EQ(p->payload[11], 0); /* identify arrived before START */
            CHECK(memcmp(p->payload + 12, "unit\0", 5) == 0);
        }
        if (p->h.type == TF_T_ACK) {
            static const uint8_t want[][3] = {{TF_C_IDENTIFY, TF_ACK_OK, 1}, {TF_C_START, TF_ACK_OK, 2},
                                              {TF_C_SET_RATE, TF_ACK_OK, 3}, {TF_C_SET_RATE, TF_ACK_BAD_ARG, 4},
                                              {TF_C_SET_RATE, TF_ACK_BAD_LENGTH, 5}, {0x1F, TF_ACK_UNKNOWN, 6},
                                              {TF_C_STOP, TF_ACK_OK, 8}};
            if (acks < 7) {
                CHECK_EQ(p->payload[0], want[acks][0]);
                CHECK_EQ(p->payload[1], want[acks][1]);
                CHECK_EQ(tf_get_u32(p->payload + 2), want[acks][2]);
            }
            acks++;
        }
    }
    CHECK_EQ(acks, 7);
    CHECK_EQ(idents, 1);
    CHECK(data >= 3 && data <= 5); /* 20 ms at 200 Hz */
}

static void test_command_parser_survives_garbage_and_byte_chunks(void)
{
    static fake_t f;
    static tf_core_t c;
    tf_hal_t hal = fake_hal(&f);
    tf_config_t cfg;
    tf_header_t h;
    uint8_t w[TF_MAX_WIRE], junk[700];
    int n, i;
    tf_config_default(&cfg);
    CHECK_EQ(tf_core_init(&c, &cfg, &hal), 0);
    for (i = 0; i < 700; i++) junk[i] = (uint8_t)(1 + (i * 37) % 255); /* longer than any packet */
    tf_core_rx(&c, junk, sizeof junk);
    tf_core_rx(&c, (const uint8_t *)"", 1); /* its delimiter */
    memset(&h, 0, sizeof h);
    h.type = TF_C_STOP; h.patch_id = 0;
    n = tf_wire_encode(&h, NULL, w, sizeof w);
    w[3] ^= 0x10;
    tf_core_rx(&c, w, (size_t)n); /* bit flip: dropped, counted */
    w[3] ^= 0x10;
    CHECK(c.running);
    for (i = 0; i < n; i++) tf_core_rx(&c, w + i, 1);
    CHECK(!c.running);
    CHECK_EQ(c.count.rx_bad, 2);
}

static void test_status_frames_for_saturation_and_dead_channel(void)
{
    static fake_t f;
    static tf_core_t c;
    tf_hal_t hal = fake_hal(&f);
    tf_config_t cfg;
    size_t n, i;
    int bad, sat_status = 0, dead_status = 0, last_dead_count = -1;
    uint32_t first_dead_flag_seq = 0xFFFFFFFFu;
    tf_config_default(&cfg);
    cfg.dead_frames = 10;
    CHECK_EQ(tf_core_init(&c, &cfg, &hal), 0);
    for (i = 0; i < 100; i++) f.field[i] = 2000;
    f.field[44] = 4095;  /* pressed to saturation */
    f.field[5] = 0;      /* open electrode */
    run_for(&c, &f, 100000); /* 20 frames */
    f.field[44] = 2000;
    run_for(&c, &f, 20000);
    n = decode_all(f.out, f.out_len, g_pk, 4096, &bad);
    CHECK_EQ(bad, 0);
    for (i = 0; i < n; i++) {
        const pkt_t *p = &g_pk[i];
        if (p->h.type == TF_T_DATA && (p->h.flags & TF_F_DEAD) && first_dead_flag_seq == 0xFFFFFFFFu)
            first_dead_flag_seq = p->h.sequence;
        if (p->h.type != TF_T_STATUS) continue;
        CHECK_EQ(p->h.payload_len, 4 + 13);
        if (p->payload[0] == TF_S_SATURATION) {
            sat_status++;
            /* set once, cleared once */
            CHECK_EQ(tf_get_u16(p->payload + 2), sat_status == 1 ? 1 : 0);
            CHECK_EQ((p->payload[4 + 44 / 8] >> (44 % 8)) & 1, sat_status == 1 ? 1 : 0);
        }
        if (p->payload[0] == TF_S_DEAD_CHANNEL) {
            dead_status++;
            last_dead_count = tf_get_u16(p->payload + 2);
            CHECK_EQ((p->payload[4 + 5 / 8] >> (5 % 8)) & 1, 1);
            CHECK_EQ(p->h.sequence, 9); /* the 10th low frame */
        }
    }
    CHECK_EQ(sat_status, 2);
    CHECK_EQ(dead_status, 1);
    CHECK_EQ(last_dead_count, 1);
    CHECK_EQ(first_dead_flag_seq, 9);
    CHECK(g_pk[0].h.flags & TF_F_SATURATED);
}

static void test_full_tx_ring_drops_whole_frames_and_reports_overrun(void)
{
    static fake_t f;
    static tf_core_t c;
    tf_hal_t hal = fake_hal(&f);
    tf_config_t cfg;
    size_t n, i;
    int bad, overrun_status = 0;
    uint32_t expect_seq = 0, gaps = 0;
    tf_config_default(&cfg);
    cfg.rate_hz = 500;
    CHECK_EQ(tf_core_init(&c, &cfg, &hal), 0);
    f.uart_budget = 0; /* host not reading */
    run_for(&c, &f, 100000); /* 50 frames x 224 B > 4096 B ring */
    CHECK(c.count.dropped > 0);
    f.uart_budget = (size_t)-1;
    run_for(&c, &f, 20000);
    n = decode_all(f.out, f.out_len, g_pk, 4096, &bad);
    CHECK_EQ(bad, 0); /* never half a frame */
    for (i = 0; i < n; i++) {
        const pkt_t *p = &g_pk[i];
        if (p->h.type == TF_T_STATUS && p->payload[0] == TF_S_OVERRUN) {
            overrun_status++;
            CHECK_EQ(tf_get_u16(p->payload + 2), c.count.dropped);
        }
        if (p->h.type == TF_T_DATA) {
            if (p->h.sequence != expect_seq) {
                gaps += p->h.sequence - expect_seq;
                CHECK(p->h.flags & TF_F_OVERRUN);
            }
            expect_seq = p->h.sequence + 1;
        }
    }
    CHECK_EQ(overrun_status, 1);
    CHECK_EQ(gaps, c.count.dropped);
}

static void test_sync_line_latches_frame_starts_on_tiled_patches(void)
{
    static fake_t fm, fs;
    static tf_core_t master, slave;
    tf_hal_t hm = fake_hal(&fm), hs = fake_hal(&fs);
    tf_config_t cm, cs;
    size_t nm, ns, i;
    int bad, k;
    tf_config_default(&cm);
    cm.patch_id = 0; cm.sync_mode = TF_SYNC_MASTER; cm.rate_hz = 250;
    cs = cm;
    cs.patch_id = 1; cs.sync_mode = TF_SYNC_SLAVE;
    CHECK_EQ(tf_core_init(&master, &cm, &hm), 0);
    CHECK_EQ(tf_core_init(&slave, &cs, &hs), 0);
    fm.slave = &slave;
    fs.now = fm.now = 5000;
    for (k = 0; k < 3000; k++) { /* ~ 100 ms on a shared timebase */
        tf_core_poll(&master);
        fs.now = fm.now;
        tf_core_poll(&slave);
        fm.now = fs.now > fm.now ? fs.now : fm.now;
        fm.now += 7;
        fs.now = fm.now;
    }
    CHECK_EQ(tf_core_us_until_due(&slave), 0xFFFFFFFFu); /* slave has no timer of its own */
    nm = decode_all(fm.out, fm.out_len, g_pk, 2048, &bad);
    CHECK_EQ(bad, 0);
    ns = decode_all(fs.out, fs.out_len, g_pk + 2048, 2048, &bad);
    CHECK_EQ(bad, 0);
    CHECK(nm >= 20);
    CHECK_EQ(ns, nm);
    CHECK_EQ(fm.sync_edges, (int)nm);
    for (i = 0; i < nm && i < ns; i++) {
        CHECK_EQ(g_pk[i].h.patch_id, 0);
        CHECK_EQ(g_pk[2048 + i].h.patch_id, 1);
        CHECK_EQ(g_pk[2048 + i].h.sequence, g_pk[i].h.sequence);
        CHECK_EQ(g_pk[2048 + i].h.timestamp_us, g_pk[i].h.timestamp_us);
        CHECK(g_pk[i].h.flags & TF_F_SYNC);
        CHECK(g_pk[2048 + i].h.flags & TF_F_SYNC);
    }
}

int main(int argc, char **argv)
{
    int i, vec_fail = 0;
    RUN(test_crc_known_answer);
    RUN(test_cobs_known_answers);
    RUN(test_cobs_roundtrip_random);
    RUN(test_cobs_decode_rejects_bad_input);
    RUN(test_packet_rejects_every_single_bit_flip);
    RUN(test_ring_wraps_and_is_all_or_nothing);
    RUN(test_scan_schedule_order_and_settling);
    RUN(test_rate_limits);
    RUN(test_pacing_200_300_500_hz);
    RUN(test_pacing_across_micros_wrap);
    RUN(test_commands);
    RUN(test_command_parser_survives_garbage_and_byte_chunks);
    RUN(test_status_frames_for_saturation_and_dead_channel);
    RUN(test_full_tx_ring_drops_whole_frames_and_reports_overrun);
    RUN(test_sync_line_latches_frame_starts_on_tiled_patches);
    for (i = 1; i < argc; i++) vec_fail += check_vector(argv[i]);
    printf("%-40s %s (%d files)\n", "test_vectors", vec_fail ? "FAIL" : "ok", argc - 1);
    if (argc < 2) { fprintf(stderr, "no vector files given\n"); tf_test_failures++; }
    printf("%d checks, %d failures\n", tf_test_checks, tf_test_failures);
    return tf_test_failures ? 1 : 0;
}

/* tf_emu.c - the firmware core on a PC: a simulated ADC in the place of the patch.
 *
 * The same tf_core as on the ESP32 scans a resistance field (ohms per cell, from a text
 * file, a stdin stream, or a built-in moving press) through the voltage-divider model
 * of firmware/README.md, at the real frame rate, and writes real frames to stdout or to
 * a pseudo-terminal. Host commands are read from the pty (or stdin). Run --help. */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "tf_core.h"

#define OUT_CAP 4096 /* like the FIFO of a USB-UART bridge */

typedef struct {
    /* options */
    double r_ref, noise_lsb, drift_ppm;
    uint32_t t0_us;
    unsigned long max_frames, hold, garbage_every, corrupt_every;
    const char *field_path, *link_path;
    int use_pty;
    /* simulated hardware */
    uint8_t rows, cols, row, col;
    double *field;       /* ohms, rows*cols per frame, nframes frames */
    size_t nframes, field_cap;
    size_t frame_idx;
    unsigned long scans_on_frame;
    int have_field;      /* stream: a complete frame arrived */
    double r0[TF_MAX_ROWS * TF_MAX_COLS];
    struct timespec start;
    uint64_t rng;
    /* stream parsing */
    char tok[64];
    size_t tok_len;
    double pending[TF_MAX_ROWS * TF_MAX_COLS];
    size_t pending_n;
    /* output */
    int out_fd, in_fd, field_fd;
    uint8_t out[OUT_CAP];
    size_t out_len;
    uint8_t frame[TF_MAX_WIRE + 64];
    size_t frame_len;
    unsigned long data_frames_out, garbage_bursts, corrupted, discarded_bytes;
    int host_present;
} emu_t;

static emu_t E;
static volatile sig_atomic_t g_stop = 0;
static tf_core_t g_core;

static void on_signal(int sig) { (void)sig; g_stop = 1; }

static uint32_t rng_u32(void)
{
    E.rng ^= E.rng << 13; E.rng ^= E.rng >> 7; E.rng ^= E.rng << 17;
    return (uint32_t)(E.rng >> 11);
}
static double rng_unit(void) { return (rng_u32() & 0xFFFFFF) / 16777216.0; }

static uint64_t elapsed_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (uint64_t)(t.tv_sec - E.start.tv_sec) * 1000000000ull + (uint64_t)t.tv_nsec - (uint64_t)E.start.tv_nsec;
}

/* ---- HAL ---------------------------------------------------------------------------- */

static void h_row(void *ctx, uint8_t r) { (void)ctx; E.row = r; }
static void h_col(void *ctx, uint8_t c) { (void)ctx; E.col = c; }
static void h_delay(void *ctx, uint32_t us) { (void)ctx; (void)us; /* time is real; settling is instant */ }

static uint32_t h_micros(void *ctx)
{
    double us = (double)elapsed_ns() / 1000.0 * (1.0 + E.drift_ppm * 1e-6);
    (void)ctx;
    return E.t0_us + (uint32_t)(uint64_t)us;
}

/* Resistance of the selected cell right now, in ohms. */
static double cell_ohms(void)
{
    size_t i = (size_t)E.row * E.cols + E.col;
    if (E.field_path && E.have_field) return E.field[E.frame_idx * E.rows * E.cols + i];
    {
        /* Built-in: per-cell resting R0 and a press circling the patch every 2 s. */
        double t = (double)elapsed_ns() * 1e-9, cx = (E.cols - 1) * (0.5 + 0.3 * cos(M_PI * t)),
               cy = (E.rows - 1) * (0.5 + 0.3 * sin(M_PI * t)), dx = E.col - cx, dy = E.row - cy;
        double g = exp(-(dx * dx + dy * dy) / (2.0 * 1.5 * 1.5));
        return E.r0[i] / (1.0 + 9.0 * g);
    }
}

/* Divider: Vcc -- R_cell -- node -- R_ref -- GND; ADC reads the node (see README.md). */
static uint16_t h_adc(void *ctx)
{
    double r = cell_ohms(), counts, n;
    (void)ctx;
    if (isnan(r) || isinf(r)) counts = 0.0;               /* open circuit */
    else if (r <= 0.0) counts = 4095.0;                     /* short */
    else counts = 4095.0 * E.r_ref / (E.r_ref + r);
    if (E.noise_lsb > 0.0) {
        n = (rng_unit() + rng_unit() + rng_unit() - 1.5) * 2.0 * E.noise_lsb;
        counts += n;
    }
    counts = floor(counts + 0.5);
    if (counts < 0) counts = 0;
    if (counts > 4095) counts = 4095;
    return (uint16_t)counts;
}

static void flush_out(void)
{
    ssize_t w;
    if (E.out_len == 0) return;
    if (!E.host_present) { E.discarded_bytes += E.out_len; E.out_len = 0; return; }
    w = write(E.out_fd, E.out, E.out_len);
    if (w > 0) {
        memmove(E.out, E.out + w, E.out_len - (size_t)w);
        E.out_len -= (size_t)w;
    } else if (w < 0 && errno == EPIPE) {
        g_stop = 1;
    } else if (w < 0 && errno == EIO) {
        E.host_present = 0; /* pty slave closed: nobody listens */
    }
}

static void out_append(const uint8_t *b, size_t n)
{
    if (E.out_len + n > OUT_CAP) n = OUT_CAP - E.out_len;
    memcpy(E.out + E.out_len, b, n);
    E.out_len += n;
}

/* One complete wire frame from the core: apply the requested line faults, queue it. */
static void emit_frame(void)
{
    uint8_t raw[TF_MAX_PACKET];
    int n = tf_cobs_decode(E.frame, E.frame_len - 1, raw, sizeof raw);
    if (n > (int)TF_HEADER_LEN && raw[3] == TF_T_DATA) {
        E.data_frames_out++;
        if (E.corrupt_every && E.data_frames_out % E.corrupt_every == 0) {
            /* Flip one payload bit and re-frame: the CRC, not COBS, must catch it. */
            int m;
            raw[TF_HEADER_LEN + rng_u32() % (uint32_t)(n - TF_HEADER_LEN - TF_CRC_LEN)] ^= (uint8_t)(1u << (rng_u32() % 8));
            m = tf_cobs_encode(raw, (size_t)n, E.frame, sizeof E.frame - 1);
            E.frame[m] = 0;
            E.frame_len = (size_t)m + 1;
            E.corrupted++;
        }
    }
    out_append(E.frame, E.frame_len);
    if (n > (int)TF_HEADER_LEN && raw[3] == TF_T_DATA && E.garbage_every &&
        E.data_frames_out % E.garbage_every == 0) {
        uint8_t junk[80];
        size_t k, len = 16 + rng_u32() % 64;
        for (k = 0; k < len; k++) junk[k] = (uint8_t)(1 + rng_u32() % 255);
        junk[len] = 0;
        out_append(junk, len + 1);
        E.garbage_bursts++;
    }
}

static size_t h_uart(void *ctx, const uint8_t *buf, size_t len)
{
    size_t i;
    (void)ctx;
    /* Accept only while a whole maximal frame (plus garbage) still fits the FIFO. */
    for (i = 0; i < len; i++) {
        if (E.frame_len == 0 && E.out_len + sizeof E.frame + 80 > OUT_CAP) {
            flush_out();
            if (E.out_len + sizeof E.frame + 80 > OUT_CAP) break;
        }
        E.frame[E.frame_len++] = buf[i];
        if (buf[i] == 0) { emit_frame(); E.frame_len = 0; }
        else if (E.frame_len >= sizeof E.frame) E.frame_len = 0; /* cannot happen with the core */
    }
    flush_out();
    return i;
}

/* ---- resistance field input ----------------------------------------------------------- */

static int push_token(void)
{
    char *end;
    double v;
    size_t n = (size_t)E.rows * E.cols;
    E.tok[E.tok_len] = 0;
    if (E.tok_len == 0) return 0;
    E.tok_len = 0;
    if (!strcmp(E.tok, "open")) v = INFINITY;
    else {
        v = strtod(E.tok, &end);
        if (*end) { fprintf(stderr, "tactoflow-emu: field: '%s' is not a number of ohms\n", E.tok); return -1; }
    }
    E.pending[E.pending_n++] = v;
    if (E.pending_n == n) {
        if (E.nframes == E.field_cap) {
            E.field_cap = E.field_cap ? 2 * E.field_cap : 16;
            E.field = realloc(E.field, E.field_cap * n * sizeof(double));
            if (!E.field) { perror("realloc"); exit(1); }
        }
        if (E.field_fd == 0) { /* stream: newest frame replaces the current one */
            memcpy(E.field, E.pending, n * sizeof(double));
            E.nframes = 1;
        } else {
            memcpy(E.field + E.nframes * n, E.pending, n * sizeof(double));
            E.nframes++;
        }
        E.have_field = 1;
        E.pending_n = 0;
    }
    return 0;
}

/* Whitespace-separated ohms; '#' starts a comment to end of line. */
static int feed_field_text(const char *s, size_t len)
{
    static int in_comment = 0;
    size_t i;
    for (i = 0; i < len; i++) {
        char ch = s[i];
        if (in_comment) { if (ch == '\n') in_comment = 0; continue; }
        if (ch == '#') { if (push_token()) return -1; in_comment = 1; continue; }
        if (ch == ' ' || ch == '\t' || ch == '\n' || ch == '\r' || ch == ',') { if (push_token()) return -1; continue; }
        if (E.tok_len + 1 >= sizeof E.tok) { fprintf(stderr, "tactoflow-emu: field: token too long\n"); return -1; }
        E.tok[E.tok_len++] = ch;
    }
    return 0;
}

static int load_field_file(const char *path)
{
    char buf[65536];
    ssize_t n;
    int fd = open(path, O_RDONLY);
    if (fd < 0) { fprintf(stderr, "tactoflow-emu: field file %s: %s\n", path, strerror(errno)); return -1; }
    E.field_fd = fd;
    while ((n = read(fd, buf, sizeof buf)) > 0)
        if (feed_field_text(buf, (size_t)n)) { close(fd); return -1; }
    if (feed_field_text("\n", 1)) { close(fd); return -1; }
    close(fd);
    if (E.nframes == 0 || E.pending_n != 0) {
        fprintf(stderr, "tactoflow-emu: field file %s: %zu values left over; need a multiple of %u (rows x cols)\n",
                path, E.pending_n, (unsigned)E.rows * E.cols);
        return -1;
    }
    E.field_fd = -1;
    return 0;
}

/* ---- main ------------------------------------------------------------------------------ */

static void usage(FILE *f)
{
    fprintf(f,
            "usage: tactoflow-emu [options]\n"
            "Run the tactoflow firmware core against a simulated 10x10 patch and stream real frames.\n\n"
            "  --rate HZ            frame rate, 200..500 (default 200)\n"
            "  --patch-id N         patch id 0..254 (default 0)\n"
            "  --rows N --cols N    grid size, up to 16 (default 10 x 10)\n"
            "  --field FILE|-       resistance field in ohms: whitespace-separated numbers, rows*cols\n"
            "                       per frame, row-major, '#' comments, 'inf'/'open' = open circuit;\n"
            "                       a file is played in a loop, '-' streams frames from stdin\n"
            "                       (default: per-cell R0 ~ 20 kOhm and a press circling every 2 s)\n"
            "  --hold N             scans per field-file frame (default 1)\n"
            "  --r-ref OHMS         divider reference resistor (default 10000)\n"
            "  --noise LSB          ADC noise, in counts (default 2; 0 = exact divider values)\n"
            "  --pty                write frames to a new pseudo-terminal; its path is the first\n"
            "                       line on stdout; commands are read from it\n"
            "  --link PATH          with --pty: also make PATH a symlink to it (replaced on restart)\n"
            "  --frames N           exit after N data frames have been written\n"
            "  --no-autostart       wait for a START command\n"
            "  --baud N             UART rate used for the rate/bandwidth check (default 2000000)\n"
            "  --t0-us N            initial device micros() (test the 2^32 wrap)\n"
            "  --drift-ppm X        device clock runs X ppm fast\n"
            "  --garbage-every N    after every Nth data frame, write 16..79 random bytes + 0x00\n"
            "  --corrupt-every N    flip one payload bit in every Nth data frame (CRC failure)\n"
            "  --seed N             noise/fault random seed (default 1)\n");
}

static unsigned long arg_ul(const char *opt, const char *v, unsigned long lo, unsigned long hi)
{
    char *end;
    unsigned long x;
    if (!v) { fprintf(stderr, "tactoflow-emu: %s needs a value\n", opt); exit(2); }
    errno = 0;
    x = strtoul(v, &end, 0);
    if (errno || *end || x < lo || x > hi) {
        fprintf(stderr, "tactoflow-emu: %s %s: expected an integer in %lu..%lu\n", opt, v, lo, hi);
        exit(2);
    }
    return x;
}

static double arg_d(const char *opt, const char *v)
{
    char *end;
    double x;
    if (!v) { fprintf(stderr, "tactoflow-emu: %s needs a value\n", opt); exit(2); }
    x = strtod(v, &end);
    if (*end) { fprintf(stderr, "tactoflow-emu: %s %s: expected a number\n", opt, v); exit(2); }
    return x;
}

static int open_pty(char *slave, size_t cap)
{
    struct termios t;
    int fd = posix_openpt(O_RDWR | O_NOCTTY);
    const char *name;
    if (fd < 0 || grantpt(fd) || unlockpt(fd) || !(name = ptsname(fd))) { perror("tactoflow-emu: pty"); return -1; }
    snprintf(slave, cap, "%s", name);
    if (tcgetattr(fd, &t) == 0) { cfmakeraw(&t); tcsetattr(fd, TCSANOW, &t); }
    return fd;
}

int main(int argc, char **argv)
{
    tf_config_t cfg;
    tf_hal_t hal;
    char slave[256] = "";
    int i;
    size_t k;
    struct sigaction sa;

    tf_config_default(&cfg);
    strcpy(cfg.name, "tactoflow-emu");
    E.r_ref = 10000.0; E.noise_lsb = 2.0; E.hold = 1; E.rows = 10; E.cols = 10; E.rng = 1;
    E.out_fd = 1; E.in_fd = 0; E.field_fd = -1;
    for (i = 1; i < argc; i++) {
        const char *o = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (!strcmp(o, "--help") || !strcmp(o, "-h")) { usage(stdout); return 0; }
        else if (!strcmp(o, "--rate")) { cfg.rate_hz = (uint16_t)arg_ul(o, v, 1, 65535); i++; }
        else if (!strcmp(o, "--patch-id")) { cfg.patch_id = (uint8_t)arg_ul(o, v, 0, 254); i++; }
        else if (!strcmp(o, "--rows")) { E.rows = (uint8_t)arg_ul(o, v, 1, TF_MAX_ROWS); i++; }
        else if (!strcmp(o, "--cols")) { E.cols = (uint8_t)arg_ul(o, v, 1, TF_MAX_COLS); i++; }
        else if (!strcmp(o, "--field")) { if (!v) { usage(stderr); return 2; } E.field_path = v; i++; }
        else if (!strcmp(o, "--hold")) { E.hold = arg_ul(o, v, 1, 1000000); i++; }
        else if (!strcmp(o, "--r-ref")) { E.r_ref = arg_d(o, v); i++; }
        else if (!strcmp(o, "--noise")) { E.noise_lsb = arg_d(o, v); i++; }
        else if (!strcmp(o, "--pty")) E.use_pty = 1;
        else if (!strcmp(o, "--link")) { if (!v) { usage(stderr); return 2; } E.link_path = v; i++; }
        else if (!strcmp(o, "--frames")) { E.max_frames = arg_ul(o, v, 1, 0xFFFFFFFFul); i++; }
        else if (!strcmp(o, "--no-autostart")) cfg.autostart = 0;
        else if (!strcmp(o, "--baud")) { cfg.uart_baud = (uint32_t)arg_ul(o, v, 9600, 20000000); i++; }
        else if (!strcmp(o, "--t0-us")) { E.t0_us = (uint32_t)arg_ul(o, v, 0, 0xFFFFFFFFul); i++; }
        else if (!strcmp(o, "--drift-ppm")) { E.drift_ppm = arg_d(o, v); i++; }
        else if (!strcmp(o, "--garbage-every")) { E.garbage_every = arg_ul(o, v, 1, 0xFFFFFFFFul); i++; }
        else if (!strcmp(o, "--corrupt-every")) { E.corrupt_every = arg_ul(o, v, 1, 0xFFFFFFFFul); i++; }
        else if (!strcmp(o, "--seed")) { E.rng = arg_ul(o, v, 1, 0xFFFFFFFFul); i++; }
        else { fprintf(stderr, "tactoflow-emu: unknown option %s (see --help)\n", o); return 2; }
    }
    if (E.link_path && !E.use_pty) { fprintf(stderr, "tactoflow-emu: --link needs --pty\n"); return 2; }
    cfg.rows = E.rows; cfg.cols = E.cols;
    if (tf_rate_check(&cfg, cfg.rate_hz) != TF_ACK_OK) {
        fprintf(stderr, "tactoflow-emu: --rate %u: not possible for %ux%u at %lu baud; use %u..%u Hz\n",
                cfg.rate_hz, E.rows, E.cols, (unsigned long)cfg.uart_baud, TF_RATE_MIN, TF_RATE_MAX);
        return 2;
    }
    for (k = 0; k < (size_t)E.rows * E.cols; k++) E.r0[k] = 20000.0 * (0.9 + 0.2 * rng_unit());
    if (E.field_path && strcmp(E.field_path, "-") != 0) {
        if (load_field_file(E.field_path)) return 2;
    } else if (E.field_path) {
        E.field_fd = 0;
        E.in_fd = -1; /* stdin carries the field, so stdout mode has no command input */
        fcntl(0, F_SETFL, fcntl(0, F_GETFL) | O_NONBLOCK);
    }

    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    signal(SIGPIPE, SIG_IGN);

    if (E.use_pty) {
        int fd = open_pty(slave, sizeof slave);
        if (fd < 0) return 1;
        if (E.link_path) {
            struct stat st;
            if (lstat(E.link_path, &st) == 0 && !S_ISLNK(st.st_mode)) {
                fprintf(stderr, "tactoflow-emu: --link %s exists and is not a symlink; pick another path\n", E.link_path);
                return 2;
            }
            unlink(E.link_path);
            if (symlink(slave, E.link_path)) { fprintf(stderr, "tactoflow-emu: --link %s: %s\n", E.link_path, strerror(errno)); return 1; }
        }
        printf("%s\n", slave);
        fflush(stdout);
        E.out_fd = fd;
        E.in_fd = fd;
    }
    fcntl(E.out_fd, F_SETFL, fcntl(E.out_fd, F_GETFL) | O_NONBLOCK);
    E.host_present = 1;

    clock_gettime(CLOCK_MONOTONIC, &E.start);
    hal.ctx = &E; hal.mux_select_row = h_row; hal.mux_select_col = h_col; hal.adc_read = h_adc;
    hal.micros = h_micros; hal.delay_us = h_delay; hal.sync_write = NULL; hal.uart_write = h_uart;
    if (tf_core_init(&g_core, &cfg, &hal)) { fprintf(stderr, "tactoflow-emu: invalid configuration\n"); return 2; }

    while (!g_stop) {
        struct pollfd pf[2];
        int npf = 0, in_idx = -1, field_idx = -1;
        uint32_t due;
        struct timespec ts;
        uint32_t before = g_core.count.frames;

        if (E.use_pty) {
            struct pollfd hp = {E.out_fd, 0, 0};
            /* POLLHUP on the master: no process has the slave open. */
            E.host_present = !(poll(&hp, 1, 0) == 1 && (hp.revents & POLLHUP));
        }
        tf_core_poll(&g_core);
        if (g_core.count.frames != before && E.field_path && E.have_field && E.field_fd != 0 &&
            ++E.scans_on_frame >= E.hold) {
            E.scans_on_frame = 0;
            E.frame_idx = (E.frame_idx + 1) % E.nframes;
        }
        flush_out();
        if (E.max_frames && E.data_frames_out >= E.max_frames && tf_ring_used(&g_core.tx) == 0 && E.out_len == 0)
            break;

        due = tf_core_us_until_due(&g_core);
        if (E.out_len || tf_ring_used(&g_core.tx)) due = due < 1000 ? due : 1000;
        if (due > 50000) due = 50000;
        ts.tv_sec = 0;
        ts.tv_nsec = (long)due * 1000L;
        if (E.in_fd >= 0) { pf[npf].fd = E.in_fd; pf[npf].events = POLLIN; in_idx = npf++; }
        if (E.field_fd == 0) { pf[npf].fd = 0; pf[npf].events = POLLIN; field_idx = npf++; }
        if (ppoll(pf, (nfds_t)npf, &ts, NULL) > 0) {
            uint8_t buf[4096];
            ssize_t n;
            if (in_idx >= 0 && (pf[in_idx].revents & POLLIN)) {
                n = read(E.in_fd, buf, sizeof buf);
                if (n > 0) tf_core_rx(&g_core, buf, (size_t)n);
                else if (n == 0 && !E.use_pty) E.in_fd = -1; /* stdin closed: keep streaming */
            }
            if (in_idx >= 0 && E.use_pty && (pf[in_idx].revents & POLLHUP)) {
                /* host gone: avoid spinning on a hung-up master */
                struct timespec nap = {0, 2000000L};
                nanosleep(&nap, NULL);
            }
            if (field_idx >= 0 && (pf[field_idx].revents & (POLLIN | POLLHUP))) {
                n = read(0, buf, sizeof buf);
                if (n > 0) { if (feed_field_text((const char *)buf, (size_t)n)) return 2; }
                else if (n == 0) E.field_fd = -2; /* stream ended: hold the last frame */
            }
        }
    }
    if (E.link_path) unlink(E.link_path);
    fprintf(stderr,
            "tactoflow-emu: %lu data frames out, %lu scanned, %lu dropped (TX full), %lu late, "
            "%lu commands, %lu bad commands, %lu corrupted, %lu garbage bursts, %lu bytes discarded (no host)\n",
            E.data_frames_out, (unsigned long)g_core.count.frames, (unsigned long)g_core.count.dropped,
            (unsigned long)g_core.count.late, (unsigned long)g_core.count.commands,
            (unsigned long)g_core.count.rx_bad, E.corrupted, E.garbage_bursts, E.discarded_bytes);
    return 0;
}

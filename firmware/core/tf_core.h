/* tf_core.h - the portable firmware: scan schedule, frame pacing, sync line, status
 * detection, TX ring and host command handling. Everything hardware goes through hal.h.
 *
 * Loop shape (ESP32 loop(), emulator main loop, unit tests alike):
 *     tf_core_rx(&core, bytes, n);   // whatever arrived from the host
 *     tf_core_poll(&core);           // scans when a frame is due, drains the TX ring
 * and, on a sync slave, the sync-line ISR calls tf_core_sync_edge(&core, micros). */
#ifndef TF_CORE_H
#define TF_CORE_H

#include <stddef.h>
#include <stdint.h>

#include "hal.h"
#include "tf_proto.h"
#include "tf_ring.h"

#define TF_FW_MAJOR 1
#define TF_FW_MINOR 0
#define TF_RATE_MIN 200u
#define TF_RATE_MAX 500u
#define TF_RING_SIZE 4096u
#define TF_NAME_LEN 16u
#define TF_I2C_BASE 0x40u /* patch id p answers on I2C address 0x40 + p */

typedef enum { TF_SYNC_NONE = 0, TF_SYNC_MASTER = 1, TF_SYNC_SLAVE = 2 } tf_sync_mode_t;

typedef struct {
    uint8_t patch_id;
    uint8_t rows, cols;          /* 10 x 10 on the paper's patch */
    uint16_t rate_hz;            /* 200..500 */
    uint16_t row_settle_us;      /* after switching the row (drive) mux */
    uint16_t col_settle_us;      /* after switching the column (sense) mux */
    uint16_t adc_us;             /* one conversion, for the time budget */
    uint32_t uart_baud;          /* for the bandwidth check on SET_RATE */
    tf_sync_mode_t sync_mode;
    uint16_t sat_threshold;      /* raw >= this: saturated (cell near 0 ohm) */
    uint16_t dead_threshold;     /* raw <= this ... */
    uint16_t dead_frames;        /* ... for this many consecutive frames: dead (open) */
    uint8_t autostart;           /* stream from boot without waiting for START */
    char name[TF_NAME_LEN];
} tf_config_t;

typedef struct {
    uint32_t frames;        /* data frames scanned */
    uint32_t dropped;       /* frames dropped because the TX ring was full */
    uint32_t late;          /* frames started more than one period late */
    uint32_t rx_bad;        /* host packets that failed COBS/CRC/length */
    uint32_t rx_ignored;    /* host packets for another patch id */
    uint32_t commands;      /* host commands executed */
} tf_counters_t;

typedef struct {
    tf_config_t cfg;
    tf_hal_t hal;
    tf_counters_t count;
    int running;
    uint32_t sequence;      /* of the next data frame */
    uint32_t last_ts;
    uint32_t next_due;      /* micros() at which the next internal-timer frame starts */
    uint32_t period_us, period_frac, frac_acc;
    volatile uint32_t sync_ts;
    volatile uint8_t sync_pending;
    uint8_t first;
    uint32_t overrun_pending;
    uint16_t raw[TF_MAX_ROWS * TF_MAX_COLS];
    uint16_t low_run[TF_MAX_ROWS * TF_MAX_COLS];
    uint8_t sat_map[TF_MAX_ROWS * TF_MAX_COLS / 8];
    uint8_t dead_map[TF_MAX_ROWS * TF_MAX_COLS / 8];
    uint8_t rx_buf[TF_MAX_WIRE];
    size_t rx_len;
    uint8_t rx_overflow;
    tf_ring_t tx;
    uint8_t tx_store[TF_RING_SIZE];
} tf_core_t;

void tf_config_default(tf_config_t *cfg);
/* Time one scan takes with this configuration, in us. */
uint32_t tf_scan_time_us(const tf_config_t *cfg);
/* 0 when `rate_hz` fits the range, the scan time and the UART bandwidth; else TF_ACK_BAD_ARG. */
int tf_rate_check(const tf_config_t *cfg, uint16_t rate_hz);
/* Returns 0, or -1 when the configuration is invalid (rows/cols/rate). */
int tf_core_init(tf_core_t *c, const tf_config_t *cfg, const tf_hal_t *hal);

void tf_core_start(tf_core_t *c);
void tf_core_stop(tf_core_t *c);
int tf_core_set_rate(tf_core_t *c, uint16_t rate_hz);

/* One pass of the main loop: scan if a frame is due, then drain the TX ring. */
void tf_core_poll(tf_core_t *c);
/* Feed bytes received from the host (any chunking); complete commands run here. */
void tf_core_rx(tf_core_t *c, const uint8_t *data, size_t len);
/* Sync-line rising edge (ISR-safe: two stores). */
void tf_core_sync_edge(tf_core_t *c, uint32_t ts_us);
/* Microseconds until the next internal-timer frame is due (0 = now; 0xFFFFFFFF = idle). */
uint32_t tf_core_us_until_due(const tf_core_t *c);

/* Scan one full frame into out[rows*cols] (row-major): the schedule of hal.h calls. */
void tf_scan_frame(const tf_config_t *cfg, const tf_hal_t *hal, uint16_t *out);

#endif

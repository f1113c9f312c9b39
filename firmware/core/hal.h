/* hal.h - the only hardware the portable core touches.
 *
 * The ESP32 glue (esp32/src/main.cpp), the emulator (emulator/tf_emu.c) and the unit
 * tests (test/) each fill one tf_hal_t. Function pointers plus a ctx pointer, so one
 * process can run several patches (the tiling tests run a sync master and a slave). */
#ifndef TF_HAL_H
#define TF_HAL_H

#include <stddef.h>
#include <stdint.h>

typedef struct tf_hal {
    void *ctx;
    /* Drive row electrode `row` through the row CD74HC4067 (S0..S3 = row). */
    void (*mux_select_row)(void *ctx, uint8_t row);
    /* Route column electrode `col` to the ADC node through the column CD74HC4067. */
    void (*mux_select_col)(void *ctx, uint8_t col);
    /* One 12-bit conversion of the divider node, 0..4095. */
    uint16_t (*adc_read)(void *ctx);
    /* Free-running microsecond counter; wraps at 2^32 (every 71.6 min). */
    uint32_t (*micros)(void *ctx);
    /* Busy-wait for mux settling; may be a no-op where time is simulated. */
    void (*delay_us)(void *ctx, uint32_t us);
    /* Drive the shared sync line (sync master only; NULL when not wired). */
    void (*sync_write)(void *ctx, int level);
    /* Non-blocking UART write: returns how many bytes were accepted (0..len). */
    size_t (*uart_write)(void *ctx, const uint8_t *buf, size_t len);
} tf_hal_t;

#endif

// main.cpp - ESP32 glue: fills tf_hal_t with Arduino-ESP32 calls and runs the core.
// Pin map and build command: firmware/README.md. Untested on hardware in this repo;
// everything below the HAL is the core the host tests and the emulator run.
#include <Arduino.h>
#include <Wire.h>
#include <driver/adc.h>

extern "C" {
#include "tf_core.h"
}

#ifndef TF_PATCH_ID
#define TF_PATCH_ID 0
#endif
#ifndef TF_SYNC_MODE
#define TF_SYNC_MODE TF_SYNC_NONE
#endif

static const uint8_t ROW_S[4] = {16, 17, 18, 19};  // row (drive) CD74HC4067 S0..S3
static const uint8_t COL_S[4] = {25, 26, 27, 14};  // column (sense) CD74HC4067 S0..S3
static const uint8_t PIN_MUX_EN = 4;               // both EN (active low)
static const uint8_t PIN_ADC = 34;                 // ADC1_CH6: column mux SIG, R_ref to GND
static const uint8_t PIN_SYNC = 23;                // shared sync line
static const uint8_t PIN_SDA = 21, PIN_SCL = 22;   // I2C: address TF_I2C_BASE + patch id
static const uint32_t BAUD = 2000000;

static tf_core_t core;

static void set_mux(const uint8_t *pins, uint8_t ch)
{
    for (int b = 0; b < 4; b++) digitalWrite(pins[b], (ch >> b) & 1);
}
static void h_row(void *, uint8_t r) { set_mux(ROW_S, r); }
static void h_col(void *, uint8_t c) { set_mux(COL_S, c); }
static uint16_t h_adc(void *) { return (uint16_t)adc1_get_raw(ADC1_CHANNEL_6); }
static uint32_t h_micros(void *) { return (uint32_t)micros(); }
static void h_delay(void *, uint32_t us) { delayMicroseconds(us); }
static void h_sync(void *, int level) { digitalWrite(PIN_SYNC, level ? HIGH : LOW); }
static size_t h_uart(void *, const uint8_t *b, size_t n)
{
    size_t room = (size_t)Serial.availableForWrite();
    return Serial.write(b, n < room ? n : room);
}

static void IRAM_ATTR on_sync() { tf_core_sync_edge(&core, (uint32_t)micros()); }

static void on_i2c_request()
{
    // Who-am-I for a bus scan of tiled patches: magic, protocol version, patch id.
    const uint8_t id[4] = {TF_MAGIC0, TF_MAGIC1, TF_VERSION, TF_PATCH_ID};
    Wire.write(id, sizeof id);
}

void setup()
{
    for (int b = 0; b < 4; b++) { pinMode(ROW_S[b], OUTPUT); pinMode(COL_S[b], OUTPUT); }
    pinMode(PIN_MUX_EN, OUTPUT);
    digitalWrite(PIN_MUX_EN, LOW);
    adc1_config_width(ADC_WIDTH_BIT_12);
    adc1_config_channel_atten(ADC1_CHANNEL_6, ADC_ATTEN_DB_11);  // ~0..3.3 V full scale
    Serial.setTxBufferSize(8192);
    Serial.begin(BAUD);
    Wire.begin((uint8_t)(TF_I2C_BASE + TF_PATCH_ID), PIN_SDA, PIN_SCL, 100000);
    Wire.onRequest(on_i2c_request);

    tf_config_t cfg;
    tf_config_default(&cfg);
    cfg.patch_id = TF_PATCH_ID;
    cfg.sync_mode = (tf_sync_mode_t)TF_SYNC_MODE;
    cfg.uart_baud = BAUD;
    strncpy(cfg.name, "tactoflow-esp32", TF_NAME_LEN - 1);
    if (cfg.sync_mode == TF_SYNC_MASTER) {
        pinMode(PIN_SYNC, OUTPUT);
        digitalWrite(PIN_SYNC, LOW);
    } else if (cfg.sync_mode == TF_SYNC_SLAVE) {
        pinMode(PIN_SYNC, INPUT_PULLDOWN);
        attachInterrupt(digitalPinToInterrupt(PIN_SYNC), on_sync, RISING);
    }
    tf_hal_t hal = {nullptr, h_row, h_col, h_adc, h_micros, h_delay, h_sync, h_uart};
    tf_core_init(&core, &cfg, &hal);
}

void loop()
{
    uint8_t buf[64];
    int n = 0;
    while (Serial.available() && n < (int)sizeof buf) buf[n++] = (uint8_t)Serial.read();
    if (n) tf_core_rx(&core, buf, (size_t)n);
    tf_core_poll(&core);
}

/* tf_ring.h - byte ring buffer for encoded frames between the scan and the UART.
 * Pushes are all-or-nothing so a full ring drops whole frames, never half of one. */
#ifndef TF_RING_H
#define TF_RING_H

#include <stddef.h>
#include <stdint.h>

typedef struct {
    uint8_t *buf;
    size_t cap;
    size_t head; /* next byte to read */
    size_t used;
} tf_ring_t;

void tf_ring_init(tf_ring_t *r, uint8_t *storage, size_t cap);
size_t tf_ring_used(const tf_ring_t *r);
size_t tf_ring_free(const tf_ring_t *r);
/* Copy all `len` bytes in, or nothing: returns 0, or -1 when they do not fit. */
int tf_ring_push(tf_ring_t *r, const uint8_t *data, size_t len);
/* Longest contiguous readable run starting at the head. */
size_t tf_ring_peek(const tf_ring_t *r, const uint8_t **data);
void tf_ring_consume(tf_ring_t *r, size_t len);

#endif

#include "tf_ring.h"

void tf_ring_init(tf_ring_t *r, uint8_t *storage, size_t cap)
{
    r->buf = storage; r->cap = cap; r->head = 0; r->used = 0;
}

size_t tf_ring_used(const tf_ring_t *r) { return r->used; }
size_t tf_ring_free(const tf_ring_t *r) { return r->cap - r->used; }

int tf_ring_push(tf_ring_t *r, const uint8_t *data, size_t len)
{
    size_t tail, i;
    if (len > tf_ring_free(r)) return -1;
    tail = (r->head + r->used) % r->cap;
    for (i = 0; i < len; i++) {
        r->buf[tail] = data[i];
        if (++tail == r->cap) tail = 0;
    }
    r->used += len;
    return 0;
}

size_t tf_ring_peek(const tf_ring_t *r, const uint8_t **data)
{
    size_t run = r->cap - r->head;
    *data = r->buf + r->head;
    return r->used < run ? r->used : run;
}

void tf_ring_consume(tf_ring_t *r, size_t len)
{
    if (len > r->used) len = r->used;
    r->head = (r->head + len) % r->cap;
    r->used -= len;
}

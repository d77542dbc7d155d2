/* bipform MCAP logger: the JSON payloads of one step from the step template, in one C call.
 *
 * The same bytes as McapLogger._templated_payloads (orchestrator/log/mcaplog.py), which stays the
 * reference and takes every step this module declines:
 *
 *   fill(pieces, slots, sizes, head, vectors, extra) -> list[bytes] | None
 *
 *   pieces   tuple of bytes: the step template cut at its "%s" (len(slots) + 1 pieces); byte
 *            0x01 in a piece stands for ``head``, byte 0x00 ends a message;
 *   slots    int32 buffer: which text fills each "%s" (index into the texts below);
 *   sizes    int32 buffer: the number of values of each vector;
 *   head     bytes put where a piece has 0x01 ('{"k":K,"t":T,"value":');
 *   vectors  sequence of 1-d C-contiguous float64 buffers (r, y_r, then the agents' signals);
 *   extra    sequence of floats appended to the vectors' values (the norms, max_error).
 *
 * texts[i] is repr(value i) (PyOS_double_to_string 'r', what repr and json.dumps use), kept
 * in a direct-mapped cache keyed by the value's bits between calls (values repeat from step to
 * step: about 70 % of the paper example's). None when a vector is not a 1-d float64 buffer
 * of its size, or a value is not finite.
 *
 *   frame(channel_ids, payloads, sequence, log_time, publish_time, offset)
 *       -> (records: bytes, starts: list[int]) | None
 *
 * The MCAP Message records of McapWriter.add_messages (orchestrator/log/mcapwrite.py): per
 * (channel id, payload) opcode 0x05, record length u64, channel id u16, sequence u32,
 * log time u64, publish time u64, payload (all little endian), concatenated; starts[i] is
 * offset plus the bytes before record i. None when an argument is out of its field's range
 * or a payload is not bytes (the Python path then builds the records or raises).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define TEXT_MAX 32 /* repr of a finite double: at most 24 characters */
typedef struct {
    char s[TEXT_MAX];
    Py_ssize_t n; /* 0: not formatted yet */
} text;

/* the cache: the GIL serialises every call */
#define CACHE_BITS 12
typedef struct {
    uint64_t bits;
    unsigned char n; /* 0: empty */
    char s[TEXT_MAX];
} cached;
static cached cache[1 << CACHE_BITS];

static int format_value(double v, text *t)
{
    uint64_t bits;
    memcpy(&bits, &v, 8);
    cached *c = &cache[(bits * UINT64_C(0x9E3779B97F4A7C15)) >> (64 - CACHE_BITS)];
    if (c->n != 0 && c->bits == bits) {
        memcpy(t->s, c->s, c->n);
        t->n = c->n;
        return 0;
    }
    char *s = PyOS_double_to_string(v, 'r', 0, Py_DTSF_ADD_DOT_0, NULL);
    if (s == NULL) return -1;
    size_t n = strlen(s);
    if (n >= TEXT_MAX) { /* cannot happen for a finite double; refuse rather than cut */
        PyMem_Free(s);
        PyErr_SetString(PyExc_ValueError, "float text longer than expected");
        return -1;
    }
    memcpy(t->s, s, n);
    t->n = (Py_ssize_t)n;
    memcpy(c->s, s, n);
    c->n = (unsigned char)n;
    c->bits = bits;
    PyMem_Free(s);
    return 0;
}

static int is_float64_vector(const Py_buffer *b)
{
    if (b->itemsize != 8 || b->ndim != 1 || b->format == NULL) return 0;
    const char *f = b->format;
    if (*f == '<' || *f == '=' || *f == '@') f++;
    return f[0] == 'd' && f[1] == '\0';
}

static PyObject *fill(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "fill(pieces, slots, sizes, head, vectors, extra)");
        return NULL;
    }
    PyObject *pieces = args[0], *vectors = args[4], *extra = args[5];
    if (!PyTuple_Check(pieces)) {
        PyErr_SetString(PyExc_TypeError, "pieces must be a tuple of bytes");
        return NULL;
    }
    Py_buffer slots = {0}, sizes = {0}, head = {0};
    PyObject *vec_seq = NULL, *extra_seq = NULL, *result = NULL;
    double *values = NULL;
    text *texts = NULL;
    char *buf = NULL;
    Py_ssize_t n_values = 0;

    if (PyObject_GetBuffer(args[1], &slots, PyBUF_SIMPLE) < 0) goto done;
    if (PyObject_GetBuffer(args[2], &sizes, PyBUF_SIMPLE) < 0) goto done;
    if (PyObject_GetBuffer(args[3], &head, PyBUF_SIMPLE) < 0) goto done;
    if (slots.len % 4 != 0 || sizes.len % 4 != 0) {
        PyErr_SetString(PyExc_ValueError, "slots and sizes must be int32 buffers");
        goto done;
    }
    Py_ssize_t n_slots = slots.len / 4, n_vec = sizes.len / 4;
    if (PyTuple_GET_SIZE(pieces) != n_slots + 1) {
        PyErr_SetString(PyExc_ValueError, "pieces must be one more than slots");
        goto done;
    }
    vec_seq = PySequence_Fast(vectors, "vectors must be a sequence");
    extra_seq = PySequence_Fast(extra, "extra must be a sequence");
    if (vec_seq == NULL || extra_seq == NULL) goto done;
    if (PySequence_Fast_GET_SIZE(vec_seq) != n_vec) goto decline;

    /* the values: every vector's, then extra */
    const int32_t *size_of = (const int32_t *)sizes.buf;
    Py_ssize_t n_extra = PySequence_Fast_GET_SIZE(extra_seq), total = n_extra;
    for (Py_ssize_t j = 0; j < n_vec; j++) {
        /* the values buffer is sized from these: a negative size would shrink it below what
           the vectors copied into it hold */
        if (size_of[j] < 0) {
            PyErr_SetString(PyExc_ValueError, "a vector size is negative");
            goto done;
        }
        total += size_of[j];
    }
    values = PyMem_Malloc((size_t)(total ? total : 1) * sizeof(double));
    if (values == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t j = 0; j < n_vec; j++) {
        Py_buffer b;
        if (PyObject_GetBuffer(PySequence_Fast_GET_ITEM(vec_seq, j), &b,
                               PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
            PyErr_Clear();
            goto decline;
        }
        int ok = is_float64_vector(&b) && b.len == 8 * (Py_ssize_t)size_of[j];
        if (ok) {
            memcpy(values + n_values, b.buf, (size_t)b.len);
            n_values += size_of[j];
        }
        PyBuffer_Release(&b);
        if (!ok) goto decline;
    }
    for (Py_ssize_t j = 0; j < n_extra; j++) {
        PyObject *v = PySequence_Fast_GET_ITEM(extra_seq, j);
        if (!PyFloat_CheckExact(v)) goto decline;
        values[n_values++] = PyFloat_AS_DOUBLE(v);
    }
    for (Py_ssize_t i = 0; i < n_values; i++)
        if (!isfinite(values[i])) goto decline;

    /* one text per value, then the pieces with the texts between them */
    texts = PyMem_Calloc((size_t)(n_values ? n_values : 1), sizeof(text));
    if (texts == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    const int32_t *slot = (const int32_t *)slots.buf;
    Py_ssize_t length = 0;
    for (Py_ssize_t i = 0; i <= n_slots; i++) {
        PyObject *p = PyTuple_GET_ITEM(pieces, i);
        if (!PyBytes_Check(p)) {
            PyErr_SetString(PyExc_TypeError, "pieces must be a tuple of bytes");
            goto done;
        }
        const char *s = PyBytes_AS_STRING(p);
        Py_ssize_t n = PyBytes_GET_SIZE(p);
        for (Py_ssize_t c = 0; c < n; c++) length += s[c] == '\1' ? head.len : 1;
        if (i == n_slots) break;
        if (slot[i] < 0 || slot[i] >= n_values) {
            PyErr_SetString(PyExc_ValueError, "a slot names no value");
            goto done;
        }
        text *t = &texts[slot[i]];
        if (t->n == 0 && format_value(values[slot[i]], t) < 0) goto done;
        length += t->n;
    }
    buf = PyMem_Malloc((size_t)(length ? length : 1));
    if (buf == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    char *w = buf;
    for (Py_ssize_t i = 0; i <= n_slots; i++) {
        PyObject *p = PyTuple_GET_ITEM(pieces, i);
        const char *s = PyBytes_AS_STRING(p);
        Py_ssize_t n = PyBytes_GET_SIZE(p);
        for (Py_ssize_t c = 0; c < n; c++) {
            if (s[c] == '\1') {
                memcpy(w, head.buf, (size_t)head.len);
                w += head.len;
            } else {
                *w++ = s[c];
            }
        }
        if (i < n_slots) {
            const text *t = &texts[slot[i]];
            memcpy(w, t->s, (size_t)t->n);
            w += t->n;
        }
    }
    /* the messages: the text cut at every 0x00 */
    result = PyList_New(0);
    if (result == NULL) goto done;
    const char *start = buf, *end = buf + length;
    for (const char *c = buf;; c++) {
        if (c == end || *c == '\0') {
            PyObject *msg = PyBytes_FromStringAndSize(start, c - start);
            if (msg == NULL || PyList_Append(result, msg) < 0) {
                Py_XDECREF(msg);
                Py_CLEAR(result);
                goto done;
            }
            Py_DECREF(msg);
            if (c == end) break;
            start = c + 1;
        }
    }
    goto done;

decline:
    result = Py_None;
    Py_INCREF(result);
done:
    PyMem_Free(texts);
    PyMem_Free(buf);
    PyMem_Free(values);
    Py_XDECREF(vec_seq);
    Py_XDECREF(extra_seq);
    if (slots.obj != NULL) PyBuffer_Release(&slots);
    if (sizes.obj != NULL) PyBuffer_Release(&sizes);
    if (head.obj != NULL) PyBuffer_Release(&head);
    return result;
}

static void put_le(unsigned char *p, uint64_t v, int n)
{
    for (int i = 0; i < n; i++) p[i] = (unsigned char)(v >> (8 * i));
}

static PyObject *frame(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError,
                        "frame(channel_ids, payloads, sequence, log_time, publish_time, offset)");
        return NULL;
    }
    unsigned long long seq = PyLong_AsUnsignedLongLong(args[2]);
    unsigned long long log_time = PyLong_AsUnsignedLongLong(args[3]);
    unsigned long long pub_time = PyLong_AsUnsignedLongLong(args[4]);
    Py_ssize_t offset = PyLong_AsSsize_t(args[5]);
    if (PyErr_Occurred() || seq > UINT32_MAX || offset < 0) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    PyObject *ids = PySequence_Fast(args[0], "channel_ids must be a sequence");
    if (ids == NULL) return NULL;
    PyObject *pays = PySequence_Fast(args[1], "payloads must be a sequence");
    if (pays == NULL) {
        Py_DECREF(ids);
        return NULL;
    }
    PyObject *result = NULL, *records = NULL, *starts = NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(pays);
    if (PySequence_Fast_GET_SIZE(ids) != n) goto decline;
    Py_ssize_t total = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *data = PySequence_Fast_GET_ITEM(pays, i);
        if (!PyBytes_CheckExact(data)) goto decline;
        total += 9 + 22 + PyBytes_GET_SIZE(data);
    }
    records = PyBytes_FromStringAndSize(NULL, total);
    starts = PyList_New(n);
    if (records == NULL || starts == NULL) goto done;
    unsigned char *w = (unsigned char *)PyBytes_AS_STRING(records);
    Py_ssize_t at = offset;
    for (Py_ssize_t i = 0; i < n; i++) {
        long cid = PyLong_AsLong(PySequence_Fast_GET_ITEM(ids, i));
        if (cid == -1 && PyErr_Occurred()) {
            PyErr_Clear();
            goto decline;
        }
        if (cid < 0 || cid > UINT16_MAX) goto decline;
        PyObject *data = PySequence_Fast_GET_ITEM(pays, i);
        Py_ssize_t len = PyBytes_GET_SIZE(data);
        PyObject *start = PyLong_FromSsize_t(at);
        if (start == NULL) goto done;
        PyList_SET_ITEM(starts, i, start);
        w[0] = 0x05;
        put_le(w + 1, (uint64_t)(22 + len), 8);
        put_le(w + 9, (uint64_t)cid, 2);
        put_le(w + 11, seq, 4);
        put_le(w + 15, log_time, 8);
        put_le(w + 23, pub_time, 8);
        memcpy(w + 31, PyBytes_AS_STRING(data), (size_t)len);
        w += 31 + len;
        at += 31 + len;
    }
    result = PyTuple_Pack(2, records, starts);
    goto done;
decline:
    result = Py_None;
    Py_INCREF(result);
done:
    Py_XDECREF(records);
    Py_XDECREF(starts);
    Py_DECREF(ids);
    Py_DECREF(pays);
    return result;
}

static PyMethodDef module_methods[] = {
    {"frame", (PyCFunction)(void (*)(void))frame, METH_FASTCALL,
     "frame(channel_ids, payloads, sequence, log_time, publish_time, offset) -> "
     "(records, starts), or None"},
    {"fill", (PyCFunction)(void (*)(void))fill, METH_FASTCALL,
     "fill(pieces, slots, sizes, head, vectors, extra) -> the step's payloads, or None"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_logfast",
    .m_doc = "The MCAP logger's step payloads in C (see orchestrator/log/mcaplog.py).",
    .m_size = -1,
    .m_methods = module_methods,
};

PyMODINIT_FUNC PyInit__logfast(void) { return PyModule_Create(&module); }

/* CPython binding of the reference decoder (dfc.c), for the tests and the benchmark: the
 * decoder itself knows nothing of Python. A table is a capsule; frames are buffers. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "dfc.h"

static void table_free(PyObject *capsule) {
    dfc_table *t = PyCapsule_GetPointer(capsule, "dfc_table");
    if (t) {
        dfc_free(t);
        PyMem_Free(t);
    }
}

static PyObject *wrap(int status, dfc_table *t, const char *error) {
    if (status) {
        PyMem_Free(t);
        PyErr_SetString(PyExc_ValueError, error);
        return NULL;
    }
    PyObject *capsule = PyCapsule_New(t, "dfc_table", table_free);
    if (!capsule) {
        dfc_free(t);
        PyMem_Free(t);
    }
    return capsule;
}

static PyObject *decode(PyObject *self, PyObject *args) {
    Py_buffer data;
    if (!PyArg_ParseTuple(args, "y*", &data)) return NULL;
    dfc_table *t = PyMem_Calloc(1, sizeof *t);
    char error[DFC_ERROR_BYTES];
    int status;
    if (!t) {
        PyBuffer_Release(&data);
        return PyErr_NoMemory();
    }
    Py_BEGIN_ALLOW_THREADS
    status = dfc_decode(data.buf, (size_t)data.len, t, error);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&data);
    return wrap(status, t, error);
}

static PyObject *load_file(PyObject *self, PyObject *args) {
    PyObject *path;
    if (!PyArg_ParseTuple(args, "O&", PyUnicode_FSConverter, &path)) return NULL;
    dfc_table *t = PyMem_Calloc(1, sizeof *t);
    char error[DFC_ERROR_BYTES];
    int status;
    if (!t) {
        Py_DECREF(path);
        return PyErr_NoMemory();
    }
    Py_BEGIN_ALLOW_THREADS
    status = dfc_load_file(PyBytes_AS_STRING(path), t, error);
    Py_END_ALLOW_THREADS
    Py_DECREF(path);
    return wrap(status, t, error);
}

static PyObject *info(PyObject *self, PyObject *args) {
    PyObject *capsule;
    if (!PyArg_ParseTuple(args, "O", &capsule)) return NULL;
    dfc_table *t = PyCapsule_GetPointer(capsule, "dfc_table");
    if (!t) return NULL;
    return Py_BuildValue("{sIsIsIsIsIsIsIsIsy#sy#sy#}", "width", t->width, "height", t->height,
                         "n_defects", t->n_defects, "nnz", t->nnz, "n_rows", t->n_rows, "bits", t->bits,
                         "block", t->block, "hops", t->hops, "geometry_digest", t->geometry_digest,
                         (Py_ssize_t)16, "pupil_digest", t->pupil_digest, (Py_ssize_t)16, "operator_digest",
                         t->operator_digest, (Py_ssize_t)16);
}

/* (table, in, out) with in and out writable/readable buffers of the panel's 3 W H items of `item` bytes. */
static dfc_table *frames(PyObject *args, Py_buffer *in, Py_buffer *out, Py_ssize_t item) {
    PyObject *capsule;
    if (!PyArg_ParseTuple(args, "Oy*w*", &capsule, in, out)) return NULL;
    dfc_table *t = PyCapsule_GetPointer(capsule, "dfc_table");
    if (t) {
        Py_ssize_t want = (Py_ssize_t)t->width * t->height * 3 * item;
        if (in->len != want || out->len != want || in->buf == out->buf) {
            PyErr_Format(PyExc_ValueError, "frames must be two distinct buffers of %zd bytes", want);
            t = NULL;
        }
    }
    if (!t) {
        PyBuffer_Release(in);
        PyBuffer_Release(out);
    }
    return t;
}

typedef void (*apply_step)(dfc_table *, const void *, void *);

static void fixed_step(dfc_table *t, const void *in, void *out) { dfc_apply_fixed(t, in, out); }
static void float_step(dfc_table *t, const void *in, void *out) { dfc_apply_float(t, in, out); }

/* One apply on the frames of (table, in, out), without the GIL. */
static PyObject *run_apply(PyObject *args, Py_ssize_t item, apply_step step) {
    Py_buffer in, out;
    dfc_table *t = frames(args, &in, &out, item);
    if (!t) return NULL;
    Py_BEGIN_ALLOW_THREADS
    step(t, in.buf, out.buf);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&in);
    PyBuffer_Release(&out);
    Py_RETURN_NONE;
}

static PyObject *apply_fixed(PyObject *self, PyObject *args) { return run_apply(args, sizeof(uint16_t), fixed_step); }
static PyObject *apply_float(PyObject *self, PyObject *args) { return run_apply(args, sizeof(float), float_step); }

static PyMethodDef methods[] = {
    {"decode", decode, METH_VARARGS, "decode(bytes) -> table: decode a .dfc table (ValueError: why not)."},
    {"load_file", load_file, METH_VARARGS, "load_file(path) -> table: read and decode a .dfc file."},
    {"info", info, METH_VARARGS, "info(table) -> dict of the header's sizes and digests."},
    {"apply_fixed", apply_fixed, METH_VARARGS, "apply_fixed(table, in_uint16, out_uint16): the integer apply."},
    {"apply_float", apply_float, METH_VARARGS, "apply_float(table, in_float32, out_float32): the float apply."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_dfc", "The .dfc reference decoder (dfc.c).", -1, methods};

PyMODINIT_FUNC PyInit__dfc(void) { return PyModule_Create(&module); }

mod accumulate;
mod bound;
mod fit;
mod map_file;
mod util;
mod map_file_mlp;
mod criterion;
mod regress;

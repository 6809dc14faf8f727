pub mod servos;
